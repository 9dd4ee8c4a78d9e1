"""The aggregator's kept layers as the heads read them: one buffer, read per layer or per chunk of frames.

The aggregator writes every layer a head reads into one carried buffer [slots, B, S, P, 2C]. Indexing a layer
out of it (`kept[layer]` -> [B, S, P, 2C]) is a copy in XLA wherever the consumer cannot fuse the slice (a DPT
head's chunk scan: 4 layers x 34 MB a frame in fp32 at 518x392). `frames(layer, start, count)` reads `count`
frames (over B*S) of one layer straight from the buffer with one dynamic slice, so a chunked head holds only its
chunk. A registered pytree (the buffer is its one leaf; the slot table is static), and a read-only Mapping
{layer: [B, S, P, 2C]} for code that wants whole layers.

on_host: the buffer lives in host memory (`VGGTConfig.offload_kept_layers`); every read then returns a device
copy of what it read (only that part moves), so the heads need not know where the buffer is.
"""

from __future__ import annotations

from typing import Iterator, Mapping

import jax

Array = jax.Array


@jax.tree_util.register_pytree_node_class
class KeptLayers(Mapping):
    """buffer [slots, B, S, P, 2C], slot_of {layer: slot index} and on_host (both static)."""

    def __init__(self, buffer: Array, slot_of: Mapping[int, int], on_host: bool = False):
        self.buffer = buffer
        self.slot_of = dict(slot_of)
        self.on_host = bool(on_host)

    # -- pytree
    def tree_flatten(self):
        return (self.buffer,), (tuple(sorted(self.slot_of.items())), self.on_host)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(children[0], dict(aux[0]), aux[1])

    def _read(self, part: Array) -> Array:
        """What a read returns: `part` itself, or its device copy when the buffer is on the host."""
        return jax.device_put(part, jax.memory.Space.Device) if self.on_host else part

    # -- Mapping {layer: [B, S, P, 2C]}
    def __getitem__(self, layer: int) -> Array:
        return self._read(self.buffer[self.slot_of[layer]])

    def __contains__(self, layer) -> bool:  # Mapping's default would read the layer
        return layer in self.slot_of

    def __iter__(self) -> Iterator[int]:
        return iter(sorted(self.slot_of))

    def __len__(self) -> int:
        return len(self.slot_of)

    def layer_shape(self, layer: int) -> tuple[int, ...]:
        """Shape of one layer, [B, S, P, 2C], without reading it."""
        if layer not in self.slot_of:
            raise KeyError(layer)
        return tuple(self.buffer.shape[1:])

    def frames(self, layer: int, start, count: int) -> Array:
        """Frames start .. start + count - 1 (over B*S; start may be traced) of one layer -> [count, P, 2C]."""
        slots, b, s = self.buffer.shape[:3]
        flat = self.buffer.reshape(slots, b * s, *self.buffer.shape[3:])
        zero = jax.numpy.zeros((), jax.numpy.int32)
        part = jax.lax.dynamic_slice(flat, (jax.numpy.int32(self.slot_of[layer]), start, zero, zero),
                                     (1, count) + flat.shape[2:])
        return self._read(part[0])

    def tokens(self, layer: int, start: int, stop: int) -> Array:
        """Tokens start .. stop - 1 of every frame of one layer (static bounds) -> [B, S, stop - start, 2C],
        with one slice of the buffer (the camera head reads token 0 this way)."""
        return self._read(self.buffer[self.slot_of[layer], :, :, start:stop])

    def as_dict(self) -> dict[int, Array]:
        """{layer: [B, S, P, 2C]} (each a slice of the buffer)."""
        return {layer: self[layer] for layer in self}
