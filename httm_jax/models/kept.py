"""The aggregator's kept layers as the heads read them: one array per layer, read whole, per chunk of frames, or
per token range.

The aggregator returns every layer a head reads as its own array [B, S, P, 2C], produced when that layer is
computed (nothing is allocated for a layer before it exists, and no buffer of all of them is carried through the
depth loop). `frames(layer, start, count)` reads `count` frames (over B*S) of one layer with one dynamic slice,
so a chunked head holds only its chunk. A registered pytree (the arrays are its leaves, in layer order; the
layer list and the placement are static), and a read-only Mapping {layer: [B, S, P, 2C]}.

on_host: the arrays live in host memory (`VGGTConfig.offload_kept_layers`); every read then returns a device copy
of what it read (only that part moves), so the heads need not know where the layers are.
"""

from __future__ import annotations

from typing import Iterator, Mapping

import jax

Array = jax.Array


@jax.tree_util.register_pytree_node_class
class KeptLayers(Mapping):
    """layers {layer index: [B, S, P, 2C]} (all of one shape and dtype) and on_host (static)."""

    def __init__(self, layers: Mapping[int, Array], on_host: bool = False):
        self.layers = {int(i): layers[i] for i in sorted(layers)}
        self.on_host = bool(on_host)
        shapes = {tuple(a.shape) for a in self.layers.values()}
        if len(shapes) > 1:
            raise ValueError(f"kept layers must share one shape [B, S, P, 2C], got {sorted(shapes)}")

    # -- pytree
    def tree_flatten(self):
        return tuple(self.layers.values()), (tuple(self.layers), self.on_host)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(dict(zip(aux[0], children)), aux[1])

    def _read(self, part: Array) -> Array:
        """What a read returns: `part` itself, or its device copy when the layers are on the host."""
        return jax.device_put(part, jax.memory.Space.Device) if self.on_host else part

    # -- Mapping {layer: [B, S, P, 2C]}
    def __getitem__(self, layer: int) -> Array:
        return self._read(self.layers[layer])

    def __contains__(self, layer) -> bool:  # Mapping's default would read the layer
        return layer in self.layers

    def __iter__(self) -> Iterator[int]:
        return iter(self.layers)

    def __len__(self) -> int:
        return len(self.layers)

    @property
    def dtype(self):
        """The storage dtype of the layers (`VGGTConfig.kept_layers_dtype`)."""
        return next(iter(self.layers.values())).dtype

    def layer_shape(self, layer: int | None = None) -> tuple[int, ...]:
        """Shape of one layer (they all share it), [B, S, P, 2C], without reading it."""
        if layer is not None and layer not in self.layers:
            raise KeyError(layer)
        return tuple(next(iter(self.layers.values())).shape)

    def frames(self, layer: int, start, count: int) -> Array:
        """Frames start .. start + count - 1 (over B*S; start may be traced) of one layer -> [count, P, 2C]."""
        a = self.layers[layer]
        flat = a.reshape(a.shape[0] * a.shape[1], *a.shape[2:])
        zero = jax.numpy.zeros((), jax.numpy.int32)
        return self._read(jax.lax.dynamic_slice(flat, (start, zero, zero), (count,) + flat.shape[1:]))

    def tokens(self, layer: int, start: int, stop: int) -> Array:
        """Tokens start .. stop - 1 of every frame of one layer (static bounds) -> [B, S, stop - start, 2C]
        (the camera head reads token 0 this way)."""
        return self._read(self.layers[layer][:, :, start:stop])

    def as_dict(self) -> dict[int, Array]:
        """{layer: [B, S, P, 2C]} (device arrays)."""
        return {layer: self[layer] for layer in self}
