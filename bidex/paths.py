"""Where BiDex's own files are: the checkout's ``models/`` and ``data/`` are found from any
working directory."""

from __future__ import annotations

import os
from pathlib import Path

#: the BiDex checkout (the package is installed editable: ``make setup``)
ROOT = Path(__file__).resolve().parents[1]


def repo_path(path: str | os.PathLike) -> Path:
    """An input path as the commands read it: as given when it is absolute or exists under the
    working directory, else the same relative path in the checkout when that exists (the
    shipped ``models/affordance.pt``, the committed ``data/affordance``), else as given, so
    an error message names what the user typed."""
    given = Path(path).expanduser()
    if given.is_absolute() or given.exists():
        return given
    in_checkout = ROOT / given
    return in_checkout if in_checkout.exists() else given
