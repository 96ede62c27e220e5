"""Error text for the one-line messages every command prints on failure."""

from __future__ import annotations


def one_line(exc: BaseException | str, limit: int = 300) -> str:
    """``exc``'s message on one line: white space (newlines included) folded to single spaces, cut
    to ``limit`` characters with ``...`` so that a library's multi-line error stays one line."""
    text = " ".join(str(exc).split())
    return text[:limit] + ("..." if len(text) > limit else "")
