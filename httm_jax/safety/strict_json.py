"""Strict JSON: numpy values converted, non-finite floats written as null, never as the NaN / Infinity tokens
strict parsers reject."""

from __future__ import annotations

import json
import math
import os
from typing import Any


def json_safe(obj: Any) -> Any:
    """numpy scalars / arrays -> Python; non-finite floats -> None; tuples -> lists; Paths -> str."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (str, bool)) or obj is None:
        return obj
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    tolist = getattr(obj, "tolist", None)                 # numpy arrays and scalars
    if tolist is not None:
        return json_safe(tolist())
    return str(obj)


def dumps_strict(obj: Any, **kwargs: Any) -> str:
    """json.dumps that never writes NaN / Infinity (they become null; see json_safe)."""
    return json.dumps(json_safe(obj), allow_nan=False, **kwargs)
