"""Torch state dict (VGGT checkpoint naming) -> Flax Linen params, by rule, checked against a target tree.

Naming rules (the Flax modules mirror the checkpoint; see docs/ARCHITECTURE.md):
  * `a.b.c` follows submodules `a` / `b` / `c`;
  * `name.N` is either list element N of a Linen submodule list (Flax names it `name_N`), or block N of a
    stacked (scanned) module `name`, whose leaves carry a leading axis of size num_blocks;
  * torch leaf `weight` maps to Flax `kernel` (Dense: (out,in)->(in,out); Conv: OIHW->HWIO), `scale`
    (LayerNorm/GroupNorm), or `weight` (kept in torch layout, e.g. ConvTranspose, MHA in_proj); any other
    leaf name (bias, gamma, camera_token, ...) is copied as is.
The target tree is a params tree of arrays or ShapeDtypeStructs (from `jax.eval_shape(model.init, ...)`),
so the mapping never guesses: every key must land on a leaf of the right shape, and every leaf must be
filled exactly once.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Iterable, Mapping

import numpy as np
from flax import traverse_util

from httm_jax.models.vggt import abstract_params

_WEIGHT_ALIASES = ("kernel", "scale", "weight")


class CheckpointMismatchError(ValueError):
    """Raised when a state dict does not fit the model: lists every missing, unexpected, mis-shaped key."""

    def __init__(self, missing=(), unexpected=(), misshaped=(), duplicated=(), prefix: str | None = None,
                 fits_without_prefix: bool = False):
        self.missing = sorted(missing)
        self.unexpected = sorted(unexpected)
        self.misshaped = sorted(misshaped)
        self.duplicated = sorted(duplicated)
        self.prefix = prefix
        lines = ["the checkpoint does not match the model config:"]
        if prefix is not None:
            fits = ("without it the keys fit the model" if fits_without_prefix
                    else "without it the keys still do not all fit the model (see below)")
            lines = [f"every key of the checkpoint carries the prefix {prefix!r} (a state dict saved from a wrapper: "
                     f"DataParallel / DistributedDataParallel, Lightning, an EMA copy); {fits}.",
                     f"  fix: save the state dict without the prefix and convert that file, e.g. in Python: "
                     f"torch.save({{k.removeprefix({prefix!r}): v for k, v in state_dict.items()}}, 'model.pt')",
                     "the keys as they are:"]
        for title, items in (
            ("missing (the model needs them, the checkpoint lacks them)", self.missing),
            ("unexpected (in the checkpoint, unknown to the model)", self.unexpected),
            ("mis-shaped (checkpoint shape vs expected torch shape)", self.misshaped),
            ("duplicated", self.duplicated),
        ):
            if items:
                lines.append(f"  {len(items)} {title}:")
                lines.extend(f"    {k}" for k in items)
        if prefix is None:
            lines.append("  fix: convert with the config the checkpoint was trained with (--config), "
                         "or pass the matching checkpoint")
        else:
            del lines[lines.index("the keys as they are:") + 1:]       # every key listed would only repeat it
            lines[-1] = f"the keys as they are: {len(self.unexpected)} unexpected, {len(self.missing)} missing"
        super().__init__("\n".join(lines))


def common_key_prefix(keys) -> str | None:
    """"module." when every key starts with that one dotted component (and has more after it), else None."""
    keys = list(keys)
    heads = {k.split(".", 1)[0] for k in keys}
    if len(heads) != 1 or not all("." in k for k in keys):
        return None
    return heads.pop() + "."


@dataclasses.dataclass(frozen=True)
class LeafTarget:
    """Where one torch tensor lands: Flax path, stack index (or None), layout transform, shapes."""

    path: tuple[str, ...]
    index: int | None
    transform: str  # "id" | "linear" | "conv"
    torch_shape: tuple[int, ...]
    flax_shape: tuple[int, ...]  # of the whole Flax leaf (stacked axis included)


def _to_flax_layout(x: np.ndarray, transform: str) -> np.ndarray:
    if transform == "linear":
        return x.T
    if transform == "conv":
        return x.transpose(2, 3, 1, 0)
    return x


_BLOCK_ROWS = 256


def _copy_into(dst: np.ndarray, x: np.ndarray, transform: str) -> None:
    """dst[...] = _to_flax_layout(x, transform), cast to dst's dtype.

    Both transforms move torch's leading (output) axis to the end, so a plain strided assignment walks
    memory with a large stride on one side; copying _BLOCK_ROWS source rows at a time keeps both sides in
    cache.
    """
    if transform == "id" or x.ndim == 0 or x.shape[0] <= _BLOCK_ROWS:
        dst[...] = _to_flax_layout(x, transform)
        return
    for i in range(0, x.shape[0], _BLOCK_ROWS):
        dst[..., i:i + _BLOCK_ROWS] = _to_flax_layout(x[i:i + _BLOCK_ROWS], transform)


def _torch_shape_of(flax_shape: tuple[int, ...], transform: str) -> tuple[int, ...]:
    if transform == "linear":
        return tuple(reversed(flax_shape))
    if transform == "conv":
        h, w, i, o = flax_shape
        return (o, i, h, w)
    return tuple(flax_shape)


def _resolve(tree: Mapping[str, Any], key: str) -> tuple[tuple[str, ...], int | None, str, tuple]:
    """Walk `tree` along a torch key; returns (flax path, stack index, transform, leaf shape).

    Raises KeyError when the key has no place in the tree.
    """
    parts = key.split(".")
    node: Any = tree
    path: list[str] = []
    index: int | None = None
    i = 0
    while i < len(parts):
        p = parts[i]
        last = i == len(parts) - 1
        if not isinstance(node, Mapping):
            raise KeyError(key)
        if last:
            names = _WEIGHT_ALIASES if p == "weight" else (p,)
            for name in names:
                if name in node and not isinstance(node[name], Mapping):
                    leaf = node[name]
                    shape = tuple(leaf.shape)
                    nd = len(shape) - (index is not None)
                    transform = "id"
                    if name == "kernel":
                        transform = {2: "linear", 4: "conv"}.get(nd, "id")
                    return tuple(path + [name]), index, transform, shape
            raise KeyError(key)
        nxt = parts[i + 1]
        if nxt.isdigit() and f"{p}_{nxt}" in node:  # Linen submodule list
            path.append(f"{p}_{nxt}")
            node = node[f"{p}_{nxt}"]
            i += 2
            continue
        if p in node:
            path.append(p)
            node = node[p]
            if nxt.isdigit() and nxt not in node:  # stacked blocks: the digit indexes the leading axis
                if index is not None:
                    raise KeyError(key)
                index = int(nxt)
                i += 2
            else:
                i += 1
            continue
        raise KeyError(key)
    raise KeyError(key)


def key_mapping(target: Mapping[str, Any], shapes: Mapping[str, tuple[int, ...]]) -> dict[str, LeafTarget]:
    """Map every torch key (name -> shape) onto the target params tree; raise one error listing all faults.

    target: a Linen params tree (the dict under "params", or including it), leaves with `.shape`.
    shapes: torch key -> torch shape, e.g. from a safetensors header.
    """
    if "params" in target and len(target) == 1:
        target = target["params"]
    flat = traverse_util.flatten_dict(target)
    filled: dict[tuple[tuple[str, ...], int | None], str] = {}
    stack_seen: dict[tuple[str, ...], set[int]] = {}
    result: dict[str, LeafTarget] = {}
    unexpected, misshaped, duplicated = [], [], []
    for key, tshape in shapes.items():
        tshape = tuple(int(s) for s in tshape)
        try:
            path, index, transform, fshape = _resolve(target, key)
        except KeyError:
            unexpected.append(key)
            continue
        per_block = fshape[1:] if index is not None else fshape
        if index is not None and index >= fshape[0]:
            unexpected.append(f"{key} (block {index} >= {fshape[0]} stacked blocks)")
            continue
        want = _torch_shape_of(per_block, transform)
        if want != tshape:
            misshaped.append(f"{key}: {list(tshape)} vs {list(want)}")
            continue
        slot = (path, index)
        if slot in filled:
            duplicated.append(f"{key} (same slot as {filled[slot]})")
            continue
        filled[slot] = key
        if index is not None:
            stack_seen.setdefault(path, set()).add(index)
        result[key] = LeafTarget(path, index, transform, tshape, fshape)
    missing = []
    for path, leaf in flat.items():
        name = ".".join(path)
        if path in stack_seen:
            n = leaf.shape[0]
            missing.extend(f"{name}[{i}]" for i in range(n) if i not in stack_seen[path])
        elif (path, None) not in filled:
            missing.append(name)
    if missing or unexpected or misshaped or duplicated:
        prefix = common_key_prefix(shapes) if len(unexpected) == len(shapes) else None
        if prefix is not None:
            try:
                key_mapping(target, {k[len(prefix):]: v for k, v in shapes.items()})
                fits = True
            except CheckpointMismatchError:
                fits = False
            raise CheckpointMismatchError(missing, unexpected, misshaped, duplicated, prefix=prefix,
                                          fits_without_prefix=fits)
        raise CheckpointMismatchError(missing, unexpected, misshaped, duplicated)
    return result


def convert_tensors(
    tensors: Iterable[tuple[str, np.ndarray]] | Mapping[str, np.ndarray],
    mapping: Mapping[str, LeafTarget],
    *,
    dtype: Any = None,
    on_tensor: Callable[[str, np.ndarray], None] | None = None,
) -> dict:
    """Fill a params tree one tensor at a time (streaming: peak memory ~ the output's size).

    tensors: (torch key, array) pairs, consumed lazily; mapping: from `key_mapping`.
    dtype: output dtype (default: each tensor's own); on_tensor: progress callback.
    """
    if isinstance(tensors, Mapping):
        tensors = tensors.items()
    out: dict[tuple[str, ...], np.ndarray] = {}
    for key, arr in tensors:
        t = mapping[key]
        arr = np.asarray(arr)
        dt = np.dtype(dtype) if dtype is not None else arr.dtype
        if t.index is None:
            # a fresh C-ordered leaf (a Fortran-ordered transpose would be copied again when written)
            dst = out[t.path] = np.empty(t.flax_shape, dtype=dt)
        else:
            buf = out.get(t.path)
            if buf is None:
                buf = out[t.path] = np.empty(t.flax_shape, dtype=dt)
            dst = buf[t.index]
        _copy_into(dst, arr, t.transform)
        if on_tensor is not None:
            on_tensor(key, arr)
    return traverse_util.unflatten_dict(out)


def from_torch_state_dict(state_dict: Mapping[str, Any], config: Any = None, *, target: Any = None,
                          dtype: Any = None) -> dict:
    """Torch-named arrays -> Linen params {"params": ...} for `VGGT(config)`.

    state_dict: key -> array (numpy, or anything np.asarray takes, torch tensors via .numpy()).
    config: a VGGTConfig (its abstract init gives the target tree), or pass `target` directly.
    Raises CheckpointMismatchError listing every missing, unexpected and mis-shaped key.
    """
    if target is None:
        target = abstract_params(config)
    arrays = {k: _as_numpy(v) for k, v in state_dict.items()}
    mapping = key_mapping(target, {k: v.shape for k, v in arrays.items()})
    return {"params": convert_tensors(arrays, mapping, dtype=dtype)}


def _as_numpy(v: Any) -> np.ndarray:
    if hasattr(v, "detach"):  # torch tensor
        v = v.detach().cpu()
        if str(v.dtype) == "torch.bfloat16":
            v = v.float()
        return v.numpy()
    return np.asarray(v)
