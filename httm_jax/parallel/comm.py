"""Communication accounting of frame-sharded global attention: analytic bytes and the compiled HLO's collectives.

`communication_bytes` states what one frame-sharded global-attention layer moves (dense and HTTM as
`httm_jax.ops.sharded.frame_sharded_attention` runs them; FastVGGT as a static-shape scheme);
`hlo_collectives` / `received_bytes` read the collectives of a compiled module so tests/parallel/test_sharding.py can
check the two agree. Analysis only: nothing in the model imports this module.
"""

from __future__ import annotations

import math
import re
from typing import Any, Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from httm_jax.ops import aggregate as agg
from httm_jax.ops import httm as ht
from httm_jax.ops.config import MERGE_NAMES, FastVGGTConfig, HTTMConfig, merge_config, merge_name
from httm_jax.ops.fastvggt import fastvggt_plan
from httm_jax.ops.sharded import _shard_configs, check_frames


def _itemsize(dtype: Any) -> int:
    return int(np.dtype(jnp.dtype(dtype)).itemsize)


_COLLECTIVES = ("all-gather", "all-reduce", "reduce-scatter", "all-to-all", "collective-permute")
_SHAPE = re.compile(r"\b(pred|s8|u8|s16|u16|f16|bf16|s32|u32|f32|s64|u64|f64)\[([0-9,]*)\]")
_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
          "s64": 8, "u64": 8, "f64": 8}


_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s*\(.*\{\s*$")


def hlo_collectives(hlo_text: str) -> list[dict]:
    """Collective ops of an (optimised) HLO module text: [{kind, bytes (result size), shape, op_name,
    computation (the HLO computation holding the op: a while body is one loop iteration's)}].

    Async pairs count once (the `-done` result); `-start` ops are skipped. An op inside a loop body is
    listed once (multiply by the trip count yourself).
    """
    out, computation = [], ""
    for line in hlo_text.splitlines():
        if line[:1] not in (" ", "") and (c := _COMPUTATION.match(line)) is not None:
            computation = c.group(1)
            continue
        m = re.search(r"=\s*(.+?)\s+(" + "|".join(_COLLECTIVES) + r")(-done)?\(", line)
        if not m or "-start(" in line:
            continue
        shapes = _SHAPE.findall(m.group(1))
        nbytes = sum(_BYTES[t] * math.prod(int(d) for d in dims.split(",") if d) for t, dims in shapes)
        name = re.search(r'op_name="([^"]*)"', line)
        out.append({"kind": m.group(2), "bytes": nbytes, "shape": m.group(1).strip(),
                    "op_name": name.group(1) if name else "", "computation": computation})
    return out


def layer_collectives(hlo_text: str, scope: str = "aggregator.blocks/",
                      loop_depth: int = 1) -> list[list[dict]]:
    """The collectives of each scanned layer body of a compiled frame-sharded VGGT: one list per HLO
    computation whose collectives come from inside `scope`'s loops exactly one loop deep (the aggregator's
    depth loop runs one frame block + global block per iteration, so each list is what one layer moves; the
    loop may sit under a method's scope, e.g. "aggregator.blocks/aggregator._scan/while/body/"). loop_depth 2:
    those of the loops inside a layer instead (the ring exchange's steps: one list per loop body, each running
    several times a layer)."""
    groups: dict[str, list[dict]] = {}
    for c in hlo_collectives(hlo_text):
        name = c["op_name"]
        inside = name.split(scope, 1)[1] if scope in name else ""
        if inside.count("while/body/") == loop_depth:
            groups.setdefault(c["computation"], []).append(c)
    return list(groups.values())


def received_bytes(collectives: Sequence[Mapping[str, Any]], num_devices: int) -> int:
    """Bytes each device receives for these collectives on a 1-D mesh of num_devices (ring algorithms):
    all-gather (D-1)/D of its result, all-reduce 2(D-1)/D, reduce-scatter (D-1) x its result, all-to-all
    (D-1)/D, collective-permute its result."""
    d = num_devices
    factor = {"all-gather": (d - 1) / d, "all-reduce": 2 * (d - 1) / d, "reduce-scatter": d - 1,
              "all-to-all": (d - 1) / d, "collective-permute": 1.0}
    return int(round(sum(c["bytes"] * factor[c["kind"]] for c in collectives)))


def communication_bytes(config: Any, frames: int, h: int, w: int, method: str, num_devices: int, *,
                        batch: int = 1, dtype: Any = None, exchange: str = "all_gather") -> dict:
    """Analytic bytes moved by ONE frame-sharded global-attention layer.

    config: a VGGTConfig (or anything with num_heads, embed_dim, num_register_tokens, compute_dtype, merge);
    its merge is used for "httm" / "fastvggt" when it is of that kind, else the paper defaults. frames S,
    patch grid h x w (image size / patch size), method "dense" | "httm" | "fastvggt", num_devices D,
    dtype: of q/k/v (default config.compute_dtype).
    Returns a dict with
      collectives: [(what, kind, bytes)]: each collective's result size on one device (the size the HLO
        shows; an all-gather's result is the gathered array);
      all_gather_bytes / all_reduce_bytes: those summed by kind;
      per_device_bytes: bytes one device receives (ring algorithms: all-gather (D-1)/D of its result,
        all-reduce 2(D-1)/D), total_bytes: summed over the D devices;
      tokens: L = S * P, tokens_moved: tokens whose keys/values (or features) are gathered.
    dense and httm are what `frame_sharded_attention` runs (checked against the compiled HLO by the tests);
    fastvggt is a static-shape scheme (what XLA's automatic partitioning of the global op also amounts to):
    its matching is global, so the dst features x (for the matching) and every candidate's best score (for
    the global top-r rank) are all-gathered; a dst cluster takes members from any device, so the per-cluster
    partial sums of q, k, v (f32, as the op accumulates) are all-reduced, after which every device holds every
    merged q, k, v; the protected / unmerged rows' k, v are all-gathered. `lower_bound_per_device_bytes` is
    the least any scheme moves (dst features, scores and every merged row's k, v, all-gathered once).
    exchange "ring" (dense and httm): the k, v blocks (merged under httm, with their per-key bias when
    the softmax needs one) travel around the devices instead of being all-gathered: one collective-permute
    of a device's block per step, `ring_steps` = D - 1 steps, so a device receives (D - 1) blocks, as many
    bytes as the all-gather's (D - 1) / D of the gathered array.
    """
    if method not in MERGE_NAMES:
        raise ValueError(f"method={method!r} is unknown: choose one of {', '.join(MERGE_NAMES)}")
    d = num_devices
    local = check_frames(frames, d)
    nh, c = config.num_heads, config.embed_dim
    e = c // nh
    special = 1 + config.num_register_tokens
    p_tok = special + h * w
    l_tok = frames * p_tok
    item = _itemsize(dtype if dtype is not None else config.compute_dtype)
    if exchange not in ("all_gather", "ring"):
        raise ValueError(f"exchange={exchange!r} is unknown: choose all_gather or ring")
    if exchange == "ring" and method == "fastvggt":
        raise ValueError("exchange='ring' is for dense and httm; FastVGGT's global matching is left to XLA")
    ring_steps = d - 1 if exchange == "ring" else 0
    col: list[tuple[str, str, int]] = []
    merge = (None if method == "dense" else config.merge if merge_name(config.merge) == method
             else merge_config(method, num_special_tokens=special))
    if method == "dense":
        if ring_steps:
            col.append(("k, v block", "collective-permute", 2 * batch * nh * (l_tok // d) * e * item))
        else:
            col.append(("k, v", "all-gather", 2 * batch * nh * l_tok * e * item))
        moved = l_tok
    elif method == "httm":
        lay = httm_shard_layout(merge, local, h, w, special, d, nh)
        slots = d * lay["kv_slots"]
        if ring_steps:
            col.append(("merged k, v block", "collective-permute", 2 * batch * nh * lay["kv_slots"] * e * item))
            if merge.proportional_attention or lay["ragged"]:
                col.append(("key bias block", "collective-permute", batch * nh * lay["kv_slots"] * 4))
        else:
            col.append(("merged k, v", "all-gather", 2 * batch * nh * slots * e * item))
            if merge.proportional_attention:
                col.append(("log cluster sizes", "all-gather", batch * nh * slots * 4))
        if lay["tau_candidates"]:
            col.append(("outlier threshold candidates", "all-gather", batch * d * lay["tau_candidates"] * 4))
        if lay["budget"] > 0 and merge.quantile == "histogram":  # radix digits (16, 15) + the count
            col.append(("outlier threshold histograms", "all-reduce", batch * ((1 << 16) + (1 << 15) + 1) * 4))
        moved = slots
    else:
        lay = fastvggt_layout(merge, frames, h, w)
        col.append(("dst features x", "all-gather", batch * lay["dst"] * c * item))
        col.append(("candidate best scores", "all-gather", batch * lay["candidates"] * 4))
        col.append(("dst-cluster sums of q, k, v and sizes", "all-reduce", batch * lay["dst"] * (3 * c + 1) * 4))
        col.append(("unmerged rows k, v", "all-gather", 2 * batch * lay["own_rows"] * c * item))
        moved = lay["dst"] + lay["own_rows"]
    ring = {"all-gather": (d - 1) / d, "all-reduce": 2 * (d - 1) / d, "collective-permute": ring_steps}
    received = sum(ring[kind] * nbytes for _, kind, nbytes in col)
    extra = {}
    if method == "fastvggt":
        # the least any scheme moves: the dst features, the scores, and every merged row's k, v
        least = batch * (lay["dst"] * c * item + lay["candidates"] * 4 + 2 * lay["rows"] * c * item)
        extra["lower_bound_per_device_bytes"] = int(round(ring["all-gather"] * least))
    return {"method": method, "frames": frames, "num_devices": d, "exchange": exchange, "ring_steps": ring_steps,
            "tokens": l_tok, "tokens_moved": int(moved), **extra, "collectives": col, "itemsize": item,
            "all_gather_bytes": int(sum(b for _, k, b in col if k == "all-gather")),
            "all_reduce_bytes": int(sum(b for _, k, b in col if k == "all-reduce")),
            "permute_bytes": int(sum(b for _, k, b in col if k == "collective-permute")),
            "per_device_bytes": int(round(received)), "total_bytes": int(round(received * d))}


def httm_shard_layout(merge: HTTMConfig, local_frames: int, h: int, w: int, special: int, num_devices: int,
                      heads: int) -> dict:
    """Static sizes of one shard's HTTM merge (from the same plans `_httm_local` uses).

    kv_slots: merged keys per device after padding (specials + the largest shard's clusters);
    kv_real: real merged keys over all devices; q_rows: rows of a device's packed query buffer (all heads);
    tau_candidates: deviations each device offers for the global outlier threshold (exact quantile).
    """
    if special != merge.num_special_tokens:
        raise ValueError(f"the model has {special} special tokens per frame but HTTMConfig.num_special_tokens="
                         f"{merge.num_special_tokens}: set it to {special}")
    p_tok = special + h * w
    cfg0, cfg1 = _shard_configs(merge, num_devices)
    anchored = num_devices > 1 and merge.first_frame_anchor
    plans = [ht.httm_plan(local_frames, p_tok, heads, c) for c in ((cfg0, cfg1) if anchored else (cfg0, cfg0))]
    ns = plans[0].num_special
    kk = max(pl.num_k_clusters for pl in plans)
    n_patch = local_frames * num_devices * h * w
    m = local_frames * h * w
    budget = agg.outlier_budget(merge.q_outlier_ratio, heads, n_patch)
    local_budget = min(budget, heads * m)
    shared = ns + max(pl.num_q_clusters for pl in plans)
    tile = ht.attention_tile(shared + -(-local_budget // heads), num_devices * (ns + kk))
    return {"kv_slots": ns + kk, "ragged": anchored and plans[0].num_k_clusters != plans[1].num_k_clusters,
            "kv_real": num_devices * ns + plans[0].num_k_clusters + (num_devices - 1) * plans[1].num_k_clusters,
            "q_rows": ht.num_tiles(heads, shared, local_budget, tile) * tile,
            "tau_candidates": local_budget if budget > 0 and merge.quantile == "exact" else 0,
            "budget": budget}


def fastvggt_layout(merge: FastVGGTConfig, frames: int, h: int, w: int) -> dict:
    """Token counts of FastVGGT's global merge (from `httm_jax.ops.fastvggt.fastvggt_plan`): dst (all of
    frame 0, the special tokens, one token per patch cell), candidates (compared with every dst), and
    own_rows: the protected tokens plus the candidates that stay unmerged (their own merged rows)."""
    plan = fastvggt_plan(frames, (h, w), merge)
    cand = int(plan.cand_idx.size)
    return {"dst": int(plan.dst_idx.size), "candidates": cand,
            "own_rows": int(plan.prot_idx.size) + cand - int(plan.r), "rows": int(plan.num_rows)}
