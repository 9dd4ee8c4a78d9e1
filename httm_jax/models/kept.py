"""The aggregator's kept layers as the heads read them: read whole, per chunk of frames, or per token range.

A kept layer is [B, S, P, 2C]. The aggregator hands most of them over in one buffer [slots, B, S, P, 2C] that its
depth loop wrote in place (`buffer` + `slot_of`), and the rest (the last layer read, or every layer when they are
offloaded) as arrays of their own (`layers`). Indexing a layer out of the buffer (`kept[layer]`) is a copy in XLA
wherever the consumer cannot fuse the slice (a DPT head's chunk scan: 4 layers x 34 MB a frame in fp32 at
518x392), so `frames(layer, start, count)` reads `count` frames (over B*S) of one layer with one dynamic slice,
from the buffer or the layer's own array, and a chunked head holds only its chunk. A registered pytree (the
buffer and the arrays are its leaves; the layer table and the placement are static), and a read-only Mapping
{layer: [B, S, P, 2C]}.

on_host: the layers live in host memory (`VGGTConfig.offload_kept_layers`); every read then returns a device copy
of what it read (only that part moves), so the heads need not know where the layers are.
"""

from __future__ import annotations

from typing import Iterator, Mapping, Optional

import jax

Array = jax.Array


@jax.tree_util.register_pytree_node_class
class KeptLayers(Mapping):
    """layers {layer: [B, S, P, 2C]} of their own, and/or buffer [slots, B, S, P, 2C] with slot_of {layer: slot};
    all of one shape and dtype; on_host (static)."""

    def __init__(self, layers: Optional[Mapping[int, Array]] = None, buffer: Optional[Array] = None,
                 slot_of: Optional[Mapping[int, int]] = None, on_host: bool = False):
        self.layers = {int(i): layers[i] for i in sorted(layers or {})}
        self.buffer = buffer
        self.slot_of = {int(k): int(v) for k, v in sorted((slot_of or {}).items())}
        self.on_host = bool(on_host)
        if (buffer is None) != (not self.slot_of):
            raise ValueError("KeptLayers: a buffer needs its slot_of table and a slot_of table its buffer")
        if set(self.layers) & set(self.slot_of):
            raise ValueError(f"layers {sorted(set(self.layers) & set(self.slot_of))} are given twice")
        shapes = {tuple(a.shape) for a in self.layers.values()}
        if buffer is not None:
            shapes.add(tuple(buffer.shape[1:]))
        if len(shapes) > 1:
            raise ValueError(f"kept layers must share one shape [B, S, P, 2C], got {sorted(shapes)}")

    # -- pytree
    def tree_flatten(self):
        return (self.buffer, *self.layers.values()), (tuple(self.layers), tuple(self.slot_of.items()), self.on_host)

    @classmethod
    def tree_unflatten(cls, aux, children):
        own, slots, on_host = aux
        return cls(dict(zip(own, children[1:])), children[0], dict(slots), on_host)

    def _read(self, part: Array) -> Array:
        """What a read returns: `part` itself, or its device copy when the layers are on the host."""
        return jax.device_put(part, jax.memory.Space.Device) if self.on_host else part

    # -- Mapping {layer: [B, S, P, 2C]}
    def __getitem__(self, layer: int) -> Array:
        if layer in self.slot_of:
            return self._read(self.buffer[self.slot_of[layer]])
        return self._read(self.layers[layer])

    def __contains__(self, layer) -> bool:  # Mapping's default would read the layer
        return layer in self.layers or layer in self.slot_of

    def __iter__(self) -> Iterator[int]:
        return iter(sorted({*self.layers, *self.slot_of}))

    def __len__(self) -> int:
        return len(self.layers) + len(self.slot_of)

    @property
    def dtype(self):
        """The storage dtype of the layers (`VGGTConfig.kept_layers_dtype`)."""
        return self.buffer.dtype if self.buffer is not None else next(iter(self.layers.values())).dtype

    def layer_shape(self, layer: int | None = None) -> tuple[int, ...]:
        """Shape of one layer (they all share it), [B, S, P, 2C], without reading it."""
        if layer is not None and layer not in self:
            raise KeyError(layer)
        if self.buffer is not None:
            return tuple(self.buffer.shape[1:])
        return tuple(next(iter(self.layers.values())).shape)

    def frames(self, layer: int, start, count: int) -> Array:
        """Frames start .. start + count - 1 (over B*S; start may be traced) of one layer -> [count, P, 2C]."""
        zero = jax.numpy.zeros((), jax.numpy.int32)
        if layer in self.slot_of:
            slots, b, s = self.buffer.shape[:3]
            flat = self.buffer.reshape(slots, b * s, *self.buffer.shape[3:])
            part = jax.lax.dynamic_slice(flat, (jax.numpy.int32(self.slot_of[layer]), start, zero, zero),
                                         (1, count) + flat.shape[2:])
            return self._read(part[0])
        a = self.layers[layer]
        flat = a.reshape(a.shape[0] * a.shape[1], *a.shape[2:])
        return self._read(jax.lax.dynamic_slice(flat, (start, zero, zero), (count,) + flat.shape[1:]))

    def tokens(self, layer: int, start: int, stop: int) -> Array:
        """Tokens start .. stop - 1 of every frame of one layer (static bounds) -> [B, S, stop - start, 2C]
        (the camera head reads token 0 this way)."""
        if layer in self.slot_of:
            return self._read(self.buffer[self.slot_of[layer], :, :, start:stop])
        return self._read(self.layers[layer][:, :, start:stop])

    def as_dict(self) -> dict[int, Array]:
        """{layer: [B, S, P, 2C]} (device arrays)."""
        return {layer: self[layer] for layer in self}
