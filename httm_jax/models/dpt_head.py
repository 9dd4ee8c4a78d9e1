"""DPT dense-prediction head of VGGT (depth, world points, and the track head's feature extractor), Flax Linen.

Pipeline per frame (frames are independent; see docs/VGGT_PORT.md "DPT heads"):
  patch tokens of 4 aggregator layers -> LayerNorm -> 1x1 conv projection -> (+0.1 * UV sincos pos-embed)
  -> resize to 4x / 2x / 1x / 0.5x of the patch grid -> 3x3 conv to `features` -> RefineNet fusion (coarse to
  fine, bilinear align_corners=True upsampling) -> 3x3 output conv -> bilinear resize to the image size
  (/ down_ratio) -> (+pos-embed) -> [feature_only: stop here] -> 3x3 conv, ReLU, 1x1 conv -> activations.

Submodules are named after the checkpoint keys (`norm`, `projects_N`, `resize_layers_N`, `scratch/...`), so
`httm_jax.weights.keys` maps a torch state dict onto them by rule. Tensors are channels-last: images
[B, S, H, W, 3], feature maps [N, h, w, C].
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from httm_jax.models._validate import int_tuple
from httm_jax.models.kept import KeptLayers
from httm_jax.ops.config import check_int
from httm_jax.ops.sharded import varying_like
from httm_jax.models.resize import resize_bilinear_align_corners
from httm_jax.utils.chunks import chunk_start, num_chunks

ACTIVATIONS = ("norm_exp", "norm", "exp", "relu", "inv_log", "xy_inv_log", "sigmoid", "linear")
CONF_ACTIVATIONS = ("expp1", "expp0", "sigmoid")
_POS_EMBED_RATIO = 0.1
_POS_EMBED_OMEGA0 = 100.0
_NORM_EPS = 1e-5  # torch nn.LayerNorm default
_HEAD_FEATURES_2 = 32  # hidden width of output_conv2, fixed in VGGT


def _check_pos_int(name: str, value, lo: int = 1) -> None:
    check_int(f"DPTHeadConfig.{name}", value, lo)


@dataclasses.dataclass(frozen=True)
class DPTHeadConfig:
    """Constructor arguments of VGGT's DPTHead (defaults as the reference; dim_in is required).

    dim_in: channels of the aggregator tokens (2 * embed_dim; 2048 for VGGT-1B).
    out_channels: projection widths of the 4 levels; intermediate_layer_idx: the aggregator layers they read.
    features: fusion width. feature_only: stop after the fusion output conv + resize (track head features).
    down_ratio: the output map is (patch_h * patch_size / down_ratio, patch_w * patch_size / down_ratio).
    output_dim: channels of the final conv (the last one is confidence). activation / conf_activation: see
    ACTIVATIONS / CONF_ACTIVATIONS.
    """

    dim_in: int
    patch_size: int = 14
    features: int = 256
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, int, int, int] = (4, 11, 17, 23)
    pos_embed: bool = True
    feature_only: bool = False
    down_ratio: int = 1
    output_dim: int = 4
    activation: str = "inv_log"
    conf_activation: str = "expp1"

    def __post_init__(self):
        for name in ("out_channels", "intermediate_layer_idx"):
            value = int_tuple("DPTHeadConfig", name, getattr(self, name))
            if len(value) != 4:
                raise ValueError(f"DPTHeadConfig.{name}={value!r} must have exactly 4 entries (one per DPT level)")
            object.__setattr__(self, name, value)
        _check_pos_int("dim_in", self.dim_in)
        _check_pos_int("patch_size", self.patch_size)
        _check_pos_int("features", self.features)
        _check_pos_int("down_ratio", self.down_ratio)
        for c in self.out_channels:
            _check_pos_int("out_channels entry", c)
        for i in self.intermediate_layer_idx:
            _check_pos_int("intermediate_layer_idx entry", i, lo=0)
        if not self.feature_only:
            if self.features % 2:
                raise ValueError(f"DPTHeadConfig.features={self.features} must be even: output_conv1 "
                                 "halves it when feature_only=False")
            _check_pos_int("output_dim", self.output_dim, lo=2)
            if self.activation not in ACTIVATIONS:
                raise ValueError(f"DPTHeadConfig.activation={self.activation!r} is unknown: choose one of "
                                 f"{', '.join(ACTIVATIONS)}")
            if self.activation == "xy_inv_log" and self.output_dim != 4:
                raise ValueError("DPTHeadConfig.activation='xy_inv_log' needs output_dim=4 (x, y, z, conf), "
                                 f"got {self.output_dim}")
            if self.conf_activation not in CONF_ACTIVATIONS:
                raise ValueError(f"DPTHeadConfig.conf_activation={self.conf_activation!r} is unknown: choose "
                                 f"one of {', '.join(CONF_ACTIVATIONS)}")
        if self.pos_embed:
            widths = list(self.out_channels) + [self.final_channels]
            bad = [c for c in widths if c % 4]
            if bad:
                raise ValueError(f"DPTHeadConfig: the sincos pos-embed needs channel counts divisible by 4, but "
                                 f"{bad} are not (out_channels={self.out_channels}, final width "
                                 f"{self.final_channels}); change them or set pos_embed=False")

    @property
    def final_channels(self) -> int:
        """Channels of the fused map after output_conv1 (the feature_only output width)."""
        return self.features if self.feature_only else self.features // 2

    @property
    def pred_channels(self) -> int:
        """Channels of the activated prediction (output_dim minus the confidence channel)."""
        return self.output_dim - 1


# ----------------------------------------------------------------------------------------------------------
# Pure helpers
# ----------------------------------------------------------------------------------------------------------

def _linspace_f32(start: float, end: float, steps: int) -> np.ndarray:
    """fp32 linspace with torch's CPU arithmetic (forward from start for the first half, back from end after)."""
    if steps == 1:
        return np.array([start], np.float32)
    s, e = np.float32(start), np.float32(end)
    step = (e - s) / np.float32(steps - 1)
    idx = np.arange(steps)
    fwd = s + step * idx.astype(np.float32)
    bwd = e - step * (steps - idx - 1).astype(np.float32)
    return np.where(idx < steps // 2, fwd, bwd).astype(np.float32)


def uv_pos_tables(h: int, w: int, channels: int, aspect_ratio: float,
                  ratio: float = _POS_EMBED_RATIO) -> tuple[np.ndarray, np.ndarray]:
    """The two factors of `uv_pos_embed`: its x block, float32 [w, channels/2] (the same for every row), and
    its y block, float32 [h, channels/2] (the same for every column), both already times `ratio`."""
    if channels % 4:
        raise ValueError(f"the UV pos-embed needs channels divisible by 4, got {channels}")
    diag = (aspect_ratio ** 2 + 1.0) ** 0.5
    span_x, span_y = aspect_ratio / diag, 1.0 / diag
    xs = _linspace_f32(-span_x * (w - 1) / w, span_x * (w - 1) / w, w)
    ys = _linspace_f32(-span_y * (h - 1) / h, span_y * (h - 1) / h, h)
    quarter = channels // 4
    freqs = 1.0 / _POS_EMBED_OMEGA0 ** (np.arange(quarter, dtype=np.float64) / quarter)

    def sincos(p):  # [n] -> [n, channels/2], computed in float64 like the reference
        ang = p.astype(np.float64)[:, None] * freqs[None, :]
        return np.concatenate([np.sin(ang), np.cos(ang)], axis=-1).astype(np.float32)

    return sincos(xs) * np.float32(ratio), sincos(ys) * np.float32(ratio)


def uv_pos_embed(h: int, w: int, channels: int, aspect_ratio: float, ratio: float = _POS_EMBED_RATIO) -> np.ndarray:
    """Scaled UV sincos embedding of an h x w grid: float32 [h, w, channels].

    UV grid: x spans +-a/sqrt(a^2+1) * (w-1)/w, y spans +-1/sqrt(a^2+1) * (h-1)/h, with a = image W / H.
    Each coordinate gets channels/2 features: [sin(p * f), cos(p * f)] with f_i = 100^(-i / (channels/4)),
    x's block first, then y's; the whole embedding is multiplied by `ratio`.
    """
    return _uv_grid(np, *uv_pos_tables(h, w, channels, aspect_ratio, ratio))


def _uv_grid(xp, tx, ty):
    """The [h, w, C] embedding from its x table [w, C/2] and y table [h, C/2] (xp: numpy or jax.numpy)."""
    (w, half), h = tx.shape, ty.shape[0]
    return xp.concatenate([xp.broadcast_to(tx[None], (h, w, half)), xp.broadcast_to(ty[:, None], (h, w, half))],
                          axis=-1)


def add_uv_pos_embed(x: jnp.ndarray, aspect_ratio: float) -> jnp.ndarray:
    """x [N, h, w, C] + uv_pos_embed(h, w, C, aspect_ratio), the same values; the embedding is broadcast from
    its two small tables inside the program, so the program carries (h + w) x C/2 constants instead of
    h x w x C (hundreds of MB at the image size, which every lowering, cache key and executable would carry)."""
    _, h, w, c = x.shape
    return x + _uv_grid(jnp, *(jnp.asarray(t, x.dtype) for t in uv_pos_tables(h, w, c, aspect_ratio)))


def _inverse_log(y):
    return jnp.sign(y) * jnp.expm1(jnp.abs(y))


def activate_head(out: jnp.ndarray, activation: str, conf_activation: str) -> tuple[jnp.ndarray, jnp.ndarray]:
    """[..., D] raw head output -> (activated first D-1 channels [..., D-1], activated confidence [...])."""
    xyz, conf = out[..., :-1], out[..., -1]
    if activation == "norm_exp":
        d = jnp.maximum(jnp.linalg.norm(xyz, axis=-1, keepdims=True), 1e-8)
        pts = xyz / d * jnp.expm1(d)
    elif activation == "norm":
        pts = xyz / jnp.linalg.norm(xyz, axis=-1, keepdims=True)
    elif activation == "exp":
        pts = jnp.exp(xyz)
    elif activation == "relu":
        pts = jax.nn.relu(xyz)
    elif activation == "inv_log":
        pts = _inverse_log(xyz)
    elif activation == "xy_inv_log":
        z = _inverse_log(xyz[..., 2:3])
        pts = jnp.concatenate([xyz[..., :2] * z, z], axis=-1)
    elif activation == "sigmoid":
        pts = jax.nn.sigmoid(xyz)
    elif activation == "linear":
        pts = xyz
    else:
        raise ValueError(f"unknown activation {activation!r}: choose one of {', '.join(ACTIVATIONS)}")
    if conf_activation == "expp1":
        conf = 1.0 + jnp.exp(conf)
    elif conf_activation == "expp0":
        conf = jnp.exp(conf)
    elif conf_activation == "sigmoid":
        conf = jax.nn.sigmoid(conf)
    else:
        raise ValueError(f"unknown conf_activation {conf_activation!r}: choose one of {', '.join(CONF_ACTIVATIONS)}")
    return pts, conf


# ----------------------------------------------------------------------------------------------------------
# Modules
# ----------------------------------------------------------------------------------------------------------

def _conv(features: int, k: int, *, stride: int = 1, use_bias: bool = True, name: str | None = None) -> nn.Conv:
    """torch Conv2d(k, stride, padding=k//2) in NHWC: explicit symmetric padding, never "SAME"."""
    p = k // 2
    return nn.Conv(features, (k, k), strides=(stride, stride), padding=((p, p), (p, p)), use_bias=use_bias,
                   name=name)


class ConvTranspose(nn.Module):
    """torch ConvTranspose2d with kernel == stride, no padding, as an exact einsum: [N,h,w,I] -> [N,h*s,w*s,O].

    Params keep the torch layout: `weight` (I, O, s, s), `bias` (O,).
    """

    features: int
    stride: int

    @nn.compact
    def __call__(self, x):
        n, h, w, i = x.shape
        s = self.stride
        init = nn.initializers.variance_scaling(1.0, "fan_in", "normal", in_axis=0, out_axis=1)
        weight = self.param("weight", init, (i, self.features, s, s))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        y = jnp.einsum("nhwi,ioab->nhawbo", x, weight.astype(x.dtype))
        return y.reshape(n, h * s, w * s, self.features) + bias.astype(x.dtype)


class ResidualConvUnit(nn.Module):
    """relu -> conv3x3 -> relu -> conv3x3, plus a skip of relu(x) (the reference's ReLU is in place)."""

    features: int

    @nn.compact
    def __call__(self, x):
        x = jax.nn.relu(x)
        out = _conv(self.features, 3, name="conv1")(x)
        out = _conv(self.features, 3, name="conv2")(jax.nn.relu(out))
        return out + x


class FeatureFusionBlock(nn.Module):
    """RefineNet block: (x + rcu1(skip)) -> rcu2 -> bilinear resize (align_corners) -> 1x1 out_conv."""

    features: int
    has_residual: bool = True

    @nn.compact
    def __call__(self, x, skip=None, size: tuple[int, int] | None = None):
        if self.has_residual:
            x = x + ResidualConvUnit(self.features, name="resConfUnit1")(skip)
        x = ResidualConvUnit(self.features, name="resConfUnit2")(x)
        if size is None:
            size = (2 * x.shape[1], 2 * x.shape[2])
        x = resize_bilinear_align_corners(x, size)
        return _conv(self.features, 1, name="out_conv")(x)


class Scratch(nn.Module):
    """The reference's `scratch` container: level convs, RefineNets and output convs."""

    config: DPTHeadConfig

    def setup(self):
        cfg = self.config
        f = cfg.features
        self.layer1_rn = _conv(f, 3, use_bias=False)
        self.layer2_rn = _conv(f, 3, use_bias=False)
        self.layer3_rn = _conv(f, 3, use_bias=False)
        self.layer4_rn = _conv(f, 3, use_bias=False)
        self.refinenet1 = FeatureFusionBlock(f)
        self.refinenet2 = FeatureFusionBlock(f)
        self.refinenet3 = FeatureFusionBlock(f)
        self.refinenet4 = FeatureFusionBlock(f, has_residual=False)
        self.output_conv1 = _conv(cfg.final_channels, 3)
        if not cfg.feature_only:
            self.output_conv2_0 = _conv(_HEAD_FEATURES_2, 3)
            self.output_conv2_2 = _conv(cfg.output_dim, 1)

    def fuse(self, feats):
        """4 level maps (4x, 2x, 1x, 0.5x the patch grid) -> fused map [N, 8*ph, 8*pw, final_channels]."""
        l1 = self.layer1_rn(feats[0])
        l2 = self.layer2_rn(feats[1])
        l3 = self.layer3_rn(feats[2])
        l4 = self.layer4_rn(feats[3])
        out = self.refinenet4(l4, size=l3.shape[1:3])
        out = self.refinenet3(out, l3, size=l2.shape[1:3])
        out = self.refinenet2(out, l2, size=l1.shape[1:3])
        out = self.refinenet1(out, l1)
        return self.output_conv1(out)

    def predict(self, x):
        """[N, H, W, final_channels] -> raw predictions [N, H, W, output_dim]."""
        return self.output_conv2_2(jax.nn.relu(self.output_conv2_0(x)))


class DPTHead(nn.Module):
    """VGGT's DPT head.

    __call__(tokens_by_layer, images, patch_start_idx, frames_chunk=8):
      tokens_by_layer: {layer index: [B, S, P, dim_in]} aggregator outputs (only config.intermediate_layer_idx
        are read; a list of every layer also works), P = patch_start_idx + (H // patch_size) * (W // patch_size).
        A `KeptLayers` (the aggregator's buffer) is read chunk by chunk straight from the buffer (device copies
        of each chunk when the buffer is in host memory, `VGGTConfig.offload_kept_layers`).
      images: [B, S, H, W, 3] (only H and W are used).
      patch_start_idx: static int, number of special tokens per frame.
      frames_chunk: frames (over B*S) processed per step (static int; None = all at once). Frames are
        independent, so the result does not depend on it; it bounds the full-resolution intermediates.
    Returns (preds [B, S, H', W', output_dim - 1], conf [B, S, H', W']), or features
    [B, S, H', W', features] when feature_only, with H' = (H // patch_size) * patch_size // down_ratio (W' alike).
    """

    config: DPTHeadConfig

    def setup(self):
        cfg = self.config
        oc = cfg.out_channels
        self.norm = nn.LayerNorm(epsilon=_NORM_EPS)
        self.projects = [_conv(c, 1) for c in oc]
        self.resize_layers_0 = ConvTranspose(oc[0], 4)
        self.resize_layers_1 = ConvTranspose(oc[1], 2)
        # resize_layers_2 is the identity (no params)
        self.resize_layers_3 = _conv(oc[3], 3, stride=2)
        self.scratch = Scratch(cfg)

    def output_size(self, height: int, width: int) -> tuple[int, int]:
        """Spatial size of the head's output maps for images of height x width."""
        p, r = self.config.patch_size, self.config.down_ratio
        return int((height // p) * p / r), int((width // p) * p / r)

    def _frames(self, tokens: tuple, height: int, width: int):
        """Head on n frames. tokens: 4 x [n, ph*pw, dim_in] patch tokens. Returns a tuple of channels-last maps."""
        cfg = self.config
        ph, pw = height // cfg.patch_size, width // cfg.patch_size
        aspect = width / height
        resizers = (self.resize_layers_0, self.resize_layers_1, None, self.resize_layers_3)
        feats = []
        for tok, project, resize in zip(tokens, self.projects, resizers):
            n = tok.shape[0]
            x = self.norm(tok)
            x = project(x.reshape(n, ph, pw, x.shape[-1]))
            if cfg.pos_embed:
                x = add_uv_pos_embed(x, aspect)
            feats.append(x if resize is None else resize(x))
        out = self.scratch.fuse(feats)
        out = resize_bilinear_align_corners(out, self.output_size(height, width))
        if cfg.pos_embed:
            out = add_uv_pos_embed(out, aspect)
        if cfg.feature_only:
            return (out,)
        return activate_head(self.scratch.predict(out), cfg.activation, cfg.conf_activation)

    def __call__(self, tokens_by_layer: Mapping[int, jnp.ndarray], images: jnp.ndarray, patch_start_idx: int,
                 frames_chunk: int | None = 8):
        cfg = self.config
        if images.ndim != 5:
            raise ValueError(f"images must be [B, S, H, W, 3] (channels-last), got shape {images.shape}")
        b, s, height, width = images.shape[:4]
        ph, pw = height // cfg.patch_size, width // cfg.patch_size
        if ph < 1 or pw < 1:
            raise ValueError(f"images of {height}x{width} are smaller than one {cfg.patch_size}px patch")
        if isinstance(patch_start_idx, (jax.Array, np.ndarray)):
            try:
                if patch_start_idx.ndim != 0 or not jnp.issubdtype(patch_start_idx.dtype, jnp.integer):
                    raise TypeError
                patch_start_idx = int(patch_start_idx)
            except TypeError:  # also jax's ConcretizationTypeError (a traced value)
                raise ValueError(f"patch_start_idx={patch_start_idx!r} must be a static Python int (under "
                                 "jit / eval_shape: static_argnums or functools.partial)") from None
        _check_pos_int_arg("patch_start_idx", patch_start_idx, lo=0)
        if isinstance(tokens_by_layer, (list, tuple)):  # the reference's list of all layers
            tokens_by_layer = dict(enumerate(tokens_by_layer))
        kept = tokens_by_layer if isinstance(tokens_by_layer, KeptLayers) else None
        tokens = []
        for idx in cfg.intermediate_layer_idx:
            if idx not in tokens_by_layer:
                raise ValueError(f"tokens_by_layer lacks layer {idx}: the DPT head reads layers "
                                 f"{cfg.intermediate_layer_idx}, got {sorted(tokens_by_layer)}")
            shape = kept.layer_shape(idx) if kept is not None else tuple(tokens_by_layer[idx].shape)
            want = (b, s, patch_start_idx + ph * pw, cfg.dim_in)
            if shape != want:
                raise ValueError(f"tokens of layer {idx} have shape {shape}, expected {list(want)} "
                                 f"([B, S, patch_start_idx + {ph}*{pw} patches, dim_in]) for images "
                                 f"{height}x{width}")
            if kept is None:
                t = tokens_by_layer[idx]
                tokens.append(t.reshape(b * s, *t.shape[2:]))
        tokens = tuple(tokens)
        n_frames = b * s
        if frames_chunk is None:
            frames_chunk = n_frames
        _check_pos_int_arg("frames_chunk", frames_chunk)
        chunk = min(int(frames_chunk), n_frames)
        n_steps = num_chunks(n_frames, chunk)
        if kept is not None:  # the chunks are read from the buffer (the whole sequence: one chunk)
            read = lambda start, n: tuple(kept.frames(i, start, n) for i in cfg.intermediate_layer_idx)  # noqa: E731
            source = jax.tree_util.tree_leaves(kept)[0]
        else:
            read = lambda start, n: tuple(jax.lax.dynamic_slice_in_dim(t, start, n, axis=0) for t in tokens)  # noqa: E731
            source = tokens[0]
        if n_steps == 1:
            outs = self._frames(tuple(t[:, patch_start_idx:] for t in read(0, n_frames)), height, width)
        else:
            outs = self._chunked(read, source, n_frames, patch_start_idx, height, width, chunk, n_steps)
        outs = tuple(o.reshape(b, s, *o.shape[1:]) for o in outs)
        return outs[0] if cfg.feature_only else outs

    def _chunked(self, read, source, n_frames, patch_start_idx, height, width, chunk, n_steps):
        """Run `_frames` on `chunk` frames at a time inside a scan (one compiled body, bounded memory).
        read(start, n) -> the 4 layers' frames start .. start + n - 1, each [n, P, dim_in]; source: an array
        they are read from (its dtype is theirs; inside shard_map, the output buffers vary as it does).

        Chunks follow utils.chunks' rule: the ragged last chunk overlaps the previous one instead of being
        padded and writes identical values on the overlap, so neither the inputs are padded nor the outputs
        sliced (no copies of the full-resolution result).
        """
        psi = patch_start_idx

        def body(mdl, bufs, step):
            start = chunk_start(step, n_frames, chunk)
            part = tuple(t[:, psi:] for t in read(start, chunk))
            outs = mdl._frames(part, height, width)
            bufs = tuple(jax.lax.dynamic_update_slice_in_dim(buf, o.astype(buf.dtype), start, axis=0)
                         for buf, o in zip(bufs, outs))
            return bufs, None

        # Output buffers [F, h, w, ...] filled chunk by chunk (the params are fp32, so the outputs are too).
        dtype = jnp.result_type(source.dtype, jnp.float32)
        size = self.output_size(height, width)
        cfg = self.config
        if cfg.feature_only:
            shapes = [(n_frames, *size, cfg.final_channels)]
        else:
            shapes = [(n_frames, *size, cfg.pred_channels), (n_frames, *size)]
        bufs = tuple(varying_like(jnp.zeros(sh, dtype), source) for sh in shapes)
        scan = nn.scan(body, variable_broadcast="params", split_rngs={"params": False}, in_axes=0,
                       length=n_steps)
        bufs, _ = scan(self, bufs, jnp.arange(n_steps))
        return bufs


def _check_pos_int_arg(name: str, value, lo: int = 1) -> None:
    check_int(name, value, lo)  # static (Python or numpy) integer
