"""Strict JSON files: what the benchmarks, `httm-vggt bench` and `httm-vggt study` write their results to."""

from __future__ import annotations

import os
import pathlib
from typing import Any, Optional, Union


def write_json(obj: Any, path: Union[str, os.PathLike], default_name: Optional[str] = None) -> pathlib.Path:
    """Write `obj` as strict JSON (numpy values as Python, NaN / Infinity as null: httm_jax.safety.dumps_strict)
    to `path`, a .json file, or a folder (then `default_name` inside it); missing parent folders are made.
    Returns the path written."""
    from httm_jax.safety import dumps_strict

    p = pathlib.Path(path)
    if p.suffix != ".json":
        if default_name is None:
            raise ValueError(f"{p} must name a .json file")
        p = p / default_name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(dumps_strict(obj, indent=1))
    return p
