"""Bounded quoting of untrusted text (request fields) in reasons and log lines.

A request field is echoed back so that a user sees what was refused, but never at full length:
a 100 k-character object id must not become a 200 KB reason and 300 KB log lines.
"""

from __future__ import annotations

#: characters of one untrusted value that a reason or a log line quotes at most
QUOTE_LIMIT = 80
ELLIPSIS = "\u2026"


def clip(text: object, limit: int = QUOTE_LIMIT) -> str:
    """``str(text)`` cut to ``limit`` characters, with '…' and the full length when cut."""
    s = str(text)
    if len(s) <= limit:
        return s
    return f"{s[:limit]}{ELLIPSIS} ({len(s)} characters)"


def quote(text: object, limit: int = QUOTE_LIMIT) -> str:
    """``repr`` of a string value, bounded like :func:`clip` (the quotes show where it ends)."""
    s = str(text)
    if len(s) <= limit:
        return repr(s)
    return f"{s[:limit]!r}{ELLIPSIS} ({len(s)} characters)"
