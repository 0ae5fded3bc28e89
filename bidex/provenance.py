"""Writing results that say where they came from.

Every file a command writes under ``results/`` carries a ``provenance`` block
(DESIGN.md §4): the command line, the git commit and whether the tree was dirty, the sha256
of each checkpoint used, the sha256 of the dataset manifest read, the validation protocol's
version and the time of writing. A reader can then tell whether a figure still matches the
code, models and data in the checkout, and rerun it.

This module imports only the standard library (numpy lazily, for JSON), so every subcommand
module can import it without importing ``bidex.cli`` back.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from bidex.paths import ROOT, repo_path

#: used when ``bidex_sim_bridge.validator`` does not declare its protocol version
_FALLBACK_PROTOCOL_VERSION = "1"


def write_json(path: str | os.PathLike | None, payload: Any) -> None:
    """Write ``payload`` to ``path`` atomically (temp file + rename), if a path was given."""
    if not path:
        return
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=_json_default) + "\n")
    tmp.replace(target)
    print(f"wrote {target}")


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj)}")


def command_line() -> str:
    """The command as the user typed it: ``bidex`` and its arguments, or for a script of the
    checkout (``scripts/*.py``) ``python scripts/<name>.py`` and its arguments."""
    script = Path(sys.argv[0]) if sys.argv and sys.argv[0] else None
    if script is not None and script.suffix == ".py" and script.parent.name == "scripts":
        return " ".join(["python", f"scripts/{script.name}", *sys.argv[1:]])
    return "bidex " + " ".join(sys.argv[1:])


def sha256_file(path: str | os.PathLike) -> str:
    """The sha256 hex digest of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def files_sha256(paths: Iterable[str | os.PathLike]) -> str:
    """One sha256 over several files, each as its checkout-relative name and its bytes (a
    missing file counts as its name alone, so deleting one changes the digest too)."""
    digest = hashlib.sha256()
    for path in paths:
        full = ROOT / path
        digest.update(repo_relative(full).encode() + b"\0")
        if full.is_file():
            digest.update(full.read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()


def repo_relative(path: str | os.PathLike) -> str:
    """``path`` relative to the checkout when it lies inside it, else as given.

    A path outside the checkout (a scratch ``out/`` model, say) is kept as given, so the
    record does not pretend it is a shipped file; its sha256 still identifies it.
    """
    resolved = Path(path).expanduser().resolve()
    try:
        return resolved.relative_to(ROOT.resolve()).as_posix()
    except ValueError:
        return str(path)


def protocol_version() -> str:
    """The validation protocol's version as ``bidex_sim_bridge.validator`` declares it."""
    try:
        from bidex_sim_bridge import validator
    except ImportError:  # the simulator's dependencies are missing: say so rather than guess
        return "unknown"
    return str(getattr(validator, "PROTOCOL_VERSION", _FALLBACK_PROTOCOL_VERSION))


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=10, check=False)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def is_tracked(name: str) -> bool:
    """Whether ``name`` (relative to the checkout) is a file git tracks there."""
    if Path(name).is_absolute():
        return False
    return _git("ls-files", "--error-unmatch", "--", name) is not None


def git_commit() -> str | None:
    """The checked-out commit, or None outside a git checkout."""
    return _git("rev-parse", "HEAD")


#: where commands write their outputs (bidex report also rewrites the README's headline
#: block): a change there is a result being written (often by the very run that asks), not a
#: change to what produced it
OUTPUT_PATHS = ("results", "docs", "README.md")


def git_dirty() -> bool | None:
    """Whether tracked files outside :data:`OUTPUT_PATHS` differ from the commit (untracked
    files do not count)."""
    excluded = [f":(exclude){d}" for d in OUTPUT_PATHS]
    status = _git("status", "--porcelain", "--untracked-files=no", "--", ".", *excluded)
    return None if status is None else bool(status)


def provenance(checkpoints: Iterable[str | os.PathLike | None] = (),
               data_manifest: str | os.PathLike | None = None,
               protocol: str | None = None,
               command: str | None = None) -> dict[str, Any]:  # fmt: skip
    """The provenance block of a results file (DESIGN.md §4).

    ``checkpoints`` are the model files the command read (missing or None entries are
    skipped): ``checkpoints`` maps those the repository tracks (by their path in it) to their
    sha256, ``untracked_checkpoints`` the others (scratch models under ``out/``, files
    elsewhere: a reader cannot fetch them by path, only recognise them by the hash).
    ``data_manifest`` is the dataset manifest it read, if any; ``protocol`` overrides the
    validator's protocol version (None: ask the validator).
    """
    hashed: dict[str, str] = {}
    untracked: dict[str, str] = {}
    for ckpt in checkpoints:
        if ckpt is None:
            continue
        path = repo_path(ckpt)  # found as the commands find it (working directory, checkout)
        if path.is_file():
            name = repo_relative(path)
            (hashed if is_tracked(name) else untracked)[name] = sha256_file(path)
    manifest_sha = None
    if data_manifest is not None and Path(data_manifest).is_file():
        manifest_sha = sha256_file(data_manifest)
    return {
        "command": command if command is not None else command_line(),
        "commit": git_commit(),
        "dirty": git_dirty(),
        "checkpoints": hashed,
        "untracked_checkpoints": untracked,
        "data_manifest_sha256": manifest_sha,
        "protocol_version": protocol if protocol is not None else protocol_version(),
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def write_result(path: str | os.PathLike | None, payload: dict[str, Any],
                 checkpoints: Iterable[str | os.PathLike | None] = (),
                 data_manifest: str | os.PathLike | None = None) -> None:  # fmt: skip
    """Write a results file: ``payload`` with its ``command`` and ``provenance`` block."""
    block = provenance(checkpoints, data_manifest)
    write_json(path, {"command": block["command"], **payload, "provenance": block})
