"""Strict JSON result files: what the benchmarks, `httm-vggt bench`, `httm-vggt study` and `httm-vggt eval`
write. Each is signed (httm_jax.safety.signed_json: `--force` may replace it later) and written atomically
through the safe-output helper (httm_jax.safety.write_output_file)."""

from __future__ import annotations

import os
import pathlib
from typing import Any, Iterable, Mapping, Optional, Union

PathLike = Union[str, os.PathLike]


def json_target(path: PathLike, default_name: Optional[str] = None) -> pathlib.Path:
    """The JSON file `path` names: a .json file, or a folder (then `default_name` inside it)."""
    p = pathlib.Path(path)
    if p.suffix != ".json":
        if default_name is None:
            raise ValueError(f"{p} must name a .json file")
        if p.suffix and not p.is_dir() or p.is_file():
            raise ValueError(f"--json {p} names a {p.suffix or 'plain'} file: give a .json file, or a folder to hold "
                             f"{default_name}")
        p = p / default_name
    return p


def write_json(obj: Mapping[str, Any], path: PathLike, default_name: Optional[str] = None, *, what: str = "results",
               check: bool = False, force: bool = False, inputs: Iterable[PathLike] = ()) -> pathlib.Path:
    """Write `obj` as signed strict JSON (numpy values as Python, NaN / Infinity as null) to
    json_target(path, default_name), atomically; missing parent folders are made. Returns the path written.

    check=False (the default): the caller checked the target before its work (safety.check_output_file), so
    what is there now is ours from this run; check=True checks here (force / inputs as check_output_file)."""
    from httm_jax.safety import signed_json, write_output_file

    p = json_target(path, default_name)
    p.parent.mkdir(parents=True, exist_ok=True)
    write_output_file(p, signed_json(obj, what, indent=1) + "\n", check=check, force=force, inputs=inputs)
    return p
