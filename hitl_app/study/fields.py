"""Bounds of the console's text fields: what a browser may put into the server's state.

A participant or study id becomes part of a file name (at most 64 characters, as
:func:`hitl_app.log.paths.sanitize_id` keeps), a study file is a path (at most 1024
characters, well below Linux's PATH_MAX of 4096). A longer value is refused with one line
naming the field; the field keeps its last accepted value.
"""

from __future__ import annotations

__all__ = ["MAX_ID_CHARS", "MAX_PATH_CHARS", "too_long"]

MAX_ID_CHARS = 64
MAX_PATH_CHARS = 1024


def too_long(value: object, *, name: str, limit: int) -> str | None:
    """The refusal, one line, when ``value`` has more than ``limit`` characters; else None."""
    n = len(str(value))
    if n <= limit:
        return None
    return f"{name}: at most {limit} characters, got {n:,}"
