"""Loading an object for a command: the library id, real-object id or mesh path a user typed,
or a one-line error that ends the command (no traceback for a typo)."""

from __future__ import annotations


def load_asset(spec: str, extent: float | None):
    """``load_object(spec, extent)``; SystemExit with the loader's message when it fails."""
    from bidex_common.objects import ObjectError, UnknownObjectError, load_object

    try:
        return load_object(spec, extent=extent)
    except (ObjectError, UnknownObjectError) as exc:
        raise SystemExit(f"error: {exc}") from None
