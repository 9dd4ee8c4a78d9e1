"""Config validation shared by the model's head configs (the integer check itself: ops.config.check_int)."""

from __future__ import annotations


def int_tuple(owner: str, name: str, value) -> tuple[int, ...]:
    """A sequence of integers as a tuple; a ValueError naming `owner.name` otherwise."""
    try:
        return tuple(int(v) for v in value)
    except TypeError:
        raise ValueError(f"{owner}.{name}={value!r} must be a sequence of 4 integers") from None
