"""Config validation shared by the model's head configs (numpy integers accepted, bools rejected)."""

from __future__ import annotations

import numpy as np


def check_config_int(owner: str, name: str, value, lo: int = 1) -> None:
    """Raise a ValueError naming `owner.name` unless value is an integer >= lo."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < lo:
        raise ValueError(f"{owner}.{name}={value!r} is invalid: it must be an integer >= {lo}")


def int_tuple(owner: str, name: str, value) -> tuple[int, ...]:
    """A sequence of integers as a tuple; a ValueError naming `owner.name` otherwise."""
    try:
        return tuple(int(v) for v in value)
    except TypeError:
        raise ValueError(f"{owner}.{name}={value!r} must be a sequence of 4 integers") from None
