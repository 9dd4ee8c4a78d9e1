"""Error-message helpers shared by the checkpoint loader and the converter."""

from __future__ import annotations


def first_line(e: BaseException, limit: int = 300) -> str:
    """The first line of str(e), at most `limit` characters: a library's error inside one of ours."""
    lines = str(e).strip().splitlines()
    return (lines[0] if lines else "")[:limit]
