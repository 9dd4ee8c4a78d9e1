"""Readable reports of a checkpoint that does not fit the model config, and of tensors that cannot be weights.

`mismatch_report(err, shapes, config, config_path)` puts one headline first when most keys mismatch (which
config was assumed, what the file looks like: its embed_dim / depth read from key shapes) and caps each
list, instead of printing every key as both missing and mis-shaped.
"""

from __future__ import annotations

import re
from typing import Any, Mapping, Sequence

LIST_CAP = 12


def describe_file(shapes: Mapping[str, Sequence[int]]) -> str:
    """What a VGGT-like state dict looks like, from its key shapes alone: embed_dim, aggregator depth, heads."""
    facts = []
    tok = shapes.get("aggregator.camera_token")
    if tok is not None and len(tok):
        facts.append(f"embed_dim {tok[-1]}")
    blocks = {int(m.group(1)) for k in shapes for m in [re.match(r"aggregator\.frame_blocks\.(\d+)\.", k)] if m}
    if blocks:
        facts.append(f"depth {max(blocks) + 1}")
    heads = [h for h in ("camera_head", "depth_head", "point_head", "track_head") if any(k.startswith(h + ".")
                                                                                          for k in shapes)]
    if heads:
        facts.append("heads: " + ", ".join(heads))
    if not facts:
        prefixes = sorted({k.split(".")[0] for k in shapes})[:5]
        facts.append(f"no VGGT aggregator keys (top-level names: {', '.join(prefixes) or 'none'})")
    return f"{len(shapes):,} tensors, " + ", ".join(facts)


def describe_config(config: Any, config_path: Any = None) -> str:
    src = f"--config {config_path}" if config_path else "the default VGGT-1B config (no --config given)"
    return (f"{src}: embed_dim {config.embed_dim}, depth {config.depth}"
            + ("" if config.enable_track else ", no track head"))


def mismatch_report(err: Any, shapes: Mapping[str, Sequence[int]], config: Any, config_path: Any = None,
                    cap: int = LIST_CAP) -> str:
    """The text of a CheckpointMismatchError (missing / unexpected / misshaped / duplicated lists) for people."""
    lists = (("missing (the model needs them, the file lacks them)", list(err.missing)),
             ("unexpected (in the file, unknown to the model)", list(err.unexpected)),
             ("mis-shaped (file shape vs expected shape)", list(err.misshaped)),
             ("duplicated", list(getattr(err, "duplicated", []))))
    n_file = max(len(shapes), 1)
    wrong = len({_key(k) for _, items in lists[1:3] for k in items})
    lines = []
    if wrong * 2 > n_file or len(err.missing) * 2 > n_file:
        lines.append(f"the file does not fit the assumed model: {wrong:,} of its {len(shapes):,} tensors are "
                     f"unexpected or mis-shaped and {len(err.missing):,} model params are missing. Assumed "
                     f"{describe_config(config, config_path)}; the file has {describe_file(shapes)}. Pass the "
                     "config it was trained with: --config CONFIG.json")
    else:
        lines.append(f"the file does not fit {describe_config(config, config_path)}:")
    for title, items in lists:
        if items:
            lines.append(f"  {len(items):,} {title}:")
            lines.extend(f"    {k}" for k in items[:cap])
            if len(items) > cap:
                lines.append(f"    ... and {len(items) - cap:,} more")
    return "\n".join(lines)


def _key(item: str) -> str:
    return item.split(":")[0].strip()


_FLOAT_CODES = ("F16", "F32", "F64", "BF16")


def is_float_dtype(code: str) -> bool:
    """A safetensors dtype code (F32, BF16, I64, BOOL, ...) or torch / numpy dtype name that is floating."""
    c = str(code).replace("torch.", "")
    return c.upper() in _FLOAT_CODES or c.upper().startswith("F8") or c in (
        "float16", "float32", "float64", "bfloat16", "half", "float", "double")
