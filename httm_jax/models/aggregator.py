"""VGGT's aggregator: DINOv2 patch embedding + alternating frame / global attention (Flax Linen).

Params under `aggregator`: `patch_embed` (DinoViT), `camera_token` [1, 2, 1, C], `register_token`
[1, 2, R, C] (index 0 for frame 0, index 1 for every other frame), and the stacks `frame_blocks` and
`global_blocks` (leading axis = depth).

Memory (as FastVGGT's VGGT*): only the layers the heads read are kept, and layers after the last one read are
never computed. The depth loop is one `lax.scan` per segment (`segments`: a run of layers with one merge
setting); every layer read but the last is written in place into a carried buffer with one slot each, and the
last is the final carry (the residual stream and the frame-block output), so the buffer is one layer smaller
than the layers read and two scan bodies cover the usual case. Their dtype is `config.kept_layers_dtype` (bf16
halves them; the heads read the rounded tokens). With `config.offload_kept_layers` a segment ends at every
layer read and each is put to host memory (`jax.memory.Space.Host`) as it is produced, with no device buffer
(with `kept_buffer`, a `KeptLayers` whose reads return device copies of what they read). `embed` and
`Aggregator.segment` run the same steps outside `apply`, one segment of `read_segments` at a time (how
`httm_jax.run` compiles one program per segment and moves each kept layer to the host between them).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn

from httm_jax.models.dino import DinoViT
from httm_jax.models.kept import KeptLayers
from httm_jax.models.layers import Block, slice_stack, stacked_param
from httm_jax.models.rope import grid_positions

Array = jax.Array
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


def special_tokens(token: Array, batch: int, frames: int) -> Array:
    """[1, 2, X, C] learned tokens -> [B, S, X, C]: index 0 for frame 0, index 1 for frames 1..S-1."""
    _, _, x, c = token.shape
    rest = jnp.broadcast_to(token[:, 1:2], (1, frames - 1, x, c))
    both = jnp.concatenate([token[:, 0:1], rest], axis=1)
    return jnp.broadcast_to(both, (batch, frames, x, c))


def normalize(images: Array) -> Array:
    """[B, S, H, W, 3] in [0, 1] -> [B*S, H, W, 3] normalised with the ImageNet mean / std (DINOv2's input)."""
    b, s, height, width, _ = images.shape
    x = (images.astype(jnp.float32) - jnp.array(IMAGE_MEAN, jnp.float32)) / jnp.array(IMAGE_STD, jnp.float32)
    return x.reshape(b * s, height, width, 3)


def frame_tokens(camera_token: Array, register_token: Array, patches: Array, batch: int, frames: int) -> Array:
    """Each frame's tokens [B*S, P, C]: camera token, R register tokens, then its patch tokens [B*S, hw, C]."""
    dim = camera_token.shape[-1]
    special = jnp.concatenate([special_tokens(camera_token, batch, frames),
                               special_tokens(register_token, batch, frames)], axis=2)
    special = special.reshape(batch * frames, -1, dim)
    return jnp.concatenate([special, patches.astype(jnp.float32)], axis=1)


def segments(num_layers: int, merged: tuple, ends: tuple = ()) -> list[tuple[int, int]]:
    """Split layers 0..num_layers-1 into maximal [start, stop) runs of equal `merged[i]` (a merge config, None
    or a bool: a scan body has one static merge setting), also ending at every layer in `ends` (the aggregator
    ends a segment after the last layer it writes into its buffer, or, offloading, at every layer read)."""
    out, start = [], 0
    for i in range(num_layers):
        if i == num_layers - 1 or merged[i] != merged[i + 1] or i in ends:
            out.append((start, i + 1))
            start = i + 1
    return out


def patch_embedder(config: Any, **kwargs: Any) -> DinoViT:
    """The aggregator's DINOv2 patch embedding of VGGTConfig `config` (kwargs: Flax module arguments, e.g. name)."""
    c = config
    return DinoViT(c.dino, img_size=c.img_size, patch_size=c.patch_size, dtype=c.compute_dtype,
                   mlp_chunk_tokens=c.mlp_chunk_tokens, **kwargs)


def embed(config: Any, params: Any, images: Array) -> Array:
    """The residual stream before the first block, outside `apply`: the aggregator's params (`patch_embed`,
    `camera_token`, `register_token`; the rest is not read) + images [B, S, H, W, 3] in [0, 1] -> tokens
    [B*S, P, C] (camera token, registers, patches), as `Aggregator.__call__` builds them."""
    b, s = images.shape[:2]
    patches = patch_embedder(config).apply({"params": params["patch_embed"]}, normalize(images))
    return frame_tokens(params["camera_token"], params["register_token"], patches, b, s)


class Aggregator(nn.Module):
    """images [B, S, H, W, 3] in [0, 1] -> {layer i: [B, S, P, 2C]} for i in `output_layers`.

    P = 1 + R + (H/p)(W/p) (camera, registers, patches). Layer i's output is concat(frame block i output,
    global block i output) on channels. `config` is a VGGTConfig. `global_attention` (a
    `httm_jax.ops.merge.GlobalAttention`; default `config.global_attention()`) is what the global blocks
    run: its merge on the layers of `config.merge_layers`, `global_attention.without_merge()` on the others;
    the frame blocks run dense attention.
    """

    config: Any
    output_layers: tuple[int, ...]
    collect_stats: bool = False  # default of __call__'s collect_stats
    global_attention: Any = None
    kept_buffer: bool = False  # return the kept layers as a `KeptLayers` (chunked reads) instead of a dict

    def attention(self) -> Any:
        """The global blocks' attention strategy (a GlobalAttention)."""
        return self.config.global_attention() if self.global_attention is None else self.global_attention

    def block(self, attention_fn: Any = None, collect_stats: bool = False) -> Block:
        """One (unbound) aggregator block: dense attention, or `attention_fn` (a global block's strategy);
        collect_stats: it sows its merge stats."""
        c = self.config
        return Block(c.num_heads, mlp_ratio=c.mlp_ratio, qk_norm=c.qk_norm, init_values=c.init_values,
                     norm_eps=1e-5, rope_freq=float(c.rope_freq), dtype=c.compute_dtype,
                     attention_fn=attention_fn, collect_stats=collect_stats,
                     mlp_chunk_tokens=c.mlp_chunk_tokens, parent=None)

    def merged_layers(self) -> tuple:
        """Per global layer its merge config (None: dense; `VGGTConfig.layer_merge` of the handed-down strategy's
        merge); equal entries share one scan."""
        merge = self.attention().merge
        return tuple(self.config.layer_merge(i, merge) if merge is not None else None
                     for i in range(self.config.depth))

    def positions(self, patch_hw: tuple[int, int], frames: int) -> tuple[Any, Any]:
        """RoPE positions: (frame blocks [P, 2], global blocks [S*P, 2]), or (None, None) without RoPE."""
        c = self.config
        if c.rope_freq <= 0:
            return None, None
        pos_np = grid_positions(*patch_hw, 1 + c.num_register_tokens)  # [P, 2]
        return jnp.asarray(pos_np), jnp.asarray(np.tile(pos_np, (frames, 1)))

    @nn.compact
    def __call__(self, images: Array, collect_stats: bool | None = None):
        """-> {layer: [B, S, P, 2C]} (kept_buffer: a `KeptLayers` of them, read per layer or per chunk of
        frames without copying whole layers); with collect_stats (default: the field), (that,
        stats): stats maps each stat name of the merge op to an array stacked over the merging global layers
        [n_merged, ...], plus "layer" [n_merged] (their indices); empty when nothing merges."""
        c = self.config
        collect = self.collect_stats if collect_stats is None else collect_stats
        b, s, height, width, _ = images.shape
        dim, reg, p = c.embed_dim, c.num_register_tokens, c.patch_size
        for i in self.output_layers:
            if not 0 <= i < c.depth:
                raise ValueError(f"aggregator output layer {i} is out of range: the model has {c.depth} layers")

        patches = patch_embedder(c, name="patch_embed")(normalize(images))  # [B*S, h*w, C]
        init = nn.initializers.normal(1e-6)
        camera_token = self.param("camera_token", init, (1, 2, 1, dim), jnp.float32)
        register_token = self.param("register_token", init, (1, 2, reg, dim), jnp.float32)
        tokens = frame_tokens(camera_token, register_token, patches, b, s)  # [B*S, P, C]

        example = jnp.zeros((1, 1, dim), jnp.float32)
        frame_params = stacked_param(self, "frame_blocks", self.block(), c.depth, example)
        global_params = stacked_param(self, "global_blocks", self.block(), c.depth, example)
        return self.blocks(frame_params, global_params, tokens, (b, s), (height // p, width // p), collect)

    def read_segments(self) -> list[tuple[int, int]]:
        """The depth loop's [start, stop) segments when every layer the heads read ends one (the layout of
        `offload_kept_layers`, and of running one segment per compiled program, `httm_jax.run`'s staged
        offload): layer stop - 1 of each segment that ends at a read layer is a kept layer; layers after the
        last one read are in none."""
        wanted = sorted(set(self.output_layers))
        return segments(wanted[-1] + 1, self.merged_layers(), tuple(wanted)) if wanted else []

    def segment(self, frame_params: Any, global_params: Any, tokens: Array, start: int, stop: int,
                batch_frames: tuple[int, int], patch_hw: tuple[int, int]) -> tuple[Array, Array]:
        """Layers start .. stop - 1 (one merge setting: a segment of `read_segments`) on the residual stream
        outside `apply`: stacked block params (all layers; sliced here) + tokens [B*S, P, C] -> (the residual
        stream after layer stop - 1 [B*S, P, C], layer stop - 1 as the heads read it [B, S, P, 2C] in
        `kept_layers_dtype`). Running the segments one after the other gives `blocks`' layers."""
        b, s = batch_frames
        pos, pos_global = self.positions(patch_hw, s)
        carry = (tokens, jnp.zeros_like(tokens), None)
        (tokens, frame_out, _), _ = self._scan(frame_params, global_params, carry, start, stop, batch_frames,
                                               patch_hw, pos, pos_global, None, False)
        return tokens, self._kept(frame_out, tokens, batch_frames)

    def _kept(self, f: Array, x: Array, batch_frames: tuple[int, int]) -> Array:
        """[B*S, P, C] frame-block and global-block outputs -> one kept layer [B, S, P, 2C] (kept_layers_dtype)."""
        b, s = batch_frames
        n_tok, dim = f.shape[1:]
        both = jnp.concatenate([f.reshape(b, s, n_tok, dim), x.reshape(b, s, n_tok, dim)], axis=-1)
        return both.astype(jnp.dtype(self.config.kept_layers_dtype))

    def _global_block(self, merge: Any, collect_stats: bool) -> Block:
        """The global block of a segment whose merge setting is `merge` (None: dense)."""
        attention = self.attention()
        if merge is not None:
            return self.block(dataclasses.replace(attention, merge=merge), collect_stats)
        return self.block(attention.without_merge())

    def _scan(self, frame_params: Any, global_params: Any, carry: tuple, start: int, stop: int,
              batch_frames: tuple[int, int], patch_hw: tuple[int, int], pos: Any, pos_global: Any,
              slot_of: Any, collect_stats: bool) -> tuple[tuple, Any]:
        """One segment's scan over layers start .. stop - 1: carry (residual stream [B*S, P, C], latest
        frame-block output [B*S, P, C], kept buffer [slots, B, S, P, 2C] or None) -> (carry, stacked merge
        stats or None). With a buffer each layer writes kept(f, g) into its slot (slot_of [depth]: the slot of
        each layer; the depth loop's writes overwrite the slots of layers not read)."""
        b, s = batch_frames
        n_tok, dim = carry[0].shape[1:]
        frame_block = self.block()
        global_block = self._global_block(self.merged_layers()[start], collect_stats)
        sow = global_block.collect_stats
        writes = carry[2] is not None

        def layer(carry, xs):
            x_in, _, out = carry
            pf, pg, slot = xs
            f = frame_block.apply({"params": pf}, x_in, pos)  # [B*S, P, C]
            g = global_block.apply({"params": pg}, f.reshape(b, s * n_tok, dim), pos_global,
                                   num_frames=s, patch_hw=patch_hw, mutable=["intermediates"] if sow else False)
            stats = None
            if sow:  # (output, {"intermediates": {"attn": {"merge_stats": (stats,)}}})
                g, state = g
                stats = state["intermediates"]["attn"]["merge_stats"][0]
            g = g.reshape(b * s, n_tok, dim)
            if writes:
                out = jax.lax.dynamic_update_index_in_dim(out, self._kept(f, g, batch_frames), slot, axis=0)
            return (g, f, out), stats

        slots = (jnp.zeros((stop - start,), jnp.int32) if slot_of is None
                 else jnp.asarray(slot_of[start:stop]))
        xs = (slice_stack(frame_params, start, stop), slice_stack(global_params, start, stop), slots)
        carry, ys = jax.lax.scan(layer, carry, xs)
        return carry, (ys if sow else None)

    def blocks(self, frame_params: Any, global_params: Any, tokens: Array, batch_frames: tuple[int, int],
               patch_hw: tuple[int, int], collect_stats: bool = False):
        """The alternating attention: stacked block params + tokens [B*S, P, C] -> the kept layers (as
        __call__). Reads no module variables (the params are arguments), so it also runs outside `apply`."""
        c = self.config
        b, s = batch_frames
        n_tok, dim = tokens.shape[1:]
        if not self.output_layers:
            return ({}, {}) if collect_stats else {}
        pos, pos_global = self.positions(patch_hw, s)

        # The depth loop is one scan per segment (a run of layers with one merge setting); the carry is the
        # residual stream and the latest frame-block output, so the last layer the heads read is the final
        # carry's concatenation. On the device the others are written in place into a carried buffer with one
        # slot each (every layer up to the second-to-last one read writes the slot of the next one read, which
        # overwrites it; the segments after that carry no buffer), so two scan bodies cover the usual case.
        # With offload_kept_layers a segment ends at every layer read instead, and each is put to the host as
        # it is produced: the device holds no buffer. Either way layers after the last one read never run.
        wanted = sorted(set(self.output_layers))
        stop_at = wanted[-1] + 1
        merged = self.merged_layers()
        kept_dtype = jnp.dtype(c.kept_layers_dtype)
        offload = c.offload_kept_layers
        slotted = [] if offload else wanted[:-1]
        ends = wanted if offload else slotted[-1:]
        slot_of = np.searchsorted(np.asarray(slotted, np.int64), np.arange(stop_at)).astype(np.int32)
        buf = jnp.zeros((len(slotted), b, s, n_tok, 2 * dim), kept_dtype) if slotted else None
        to_kept = (lambda t: jax.device_put(t, jax.memory.Space.Host)) if offload else (lambda t: t)

        layers, run_stats = {}, []
        frame_out = jnp.zeros_like(tokens)
        for start, stop in segments(stop_at, merged, ends):
            writes = bool(slotted) and start <= slotted[-1]
            carry = (tokens, frame_out, buf if writes else None)
            (tokens, frame_out, out), ys = self._scan(frame_params, global_params, carry, start, stop, batch_frames,
                                                      patch_hw, pos, pos_global, slot_of, collect_stats)
            if writes:
                buf = out
            if stop - 1 in wanted and stop - 1 not in slotted:
                layers[stop - 1] = to_kept(self._kept(frame_out, tokens, batch_frames))
            if ys is not None:
                run_stats.append({"layer": jnp.arange(start, stop, dtype=jnp.int32), **ys})
        if self.kept_buffer:
            layers = KeptLayers(layers, buf, {layer_idx: i for i, layer_idx in enumerate(slotted)}, on_host=offload)
        else:
            layers.update({layer_idx: buf[i] for i, layer_idx in enumerate(slotted)})
            layers = dict(sorted(layers.items()))
        if not collect_stats:
            return layers
        stats = {}
        if run_stats:
            stats = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0), *run_stats)
        return layers, stats
