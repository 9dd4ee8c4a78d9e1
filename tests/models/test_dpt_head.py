"""DPT head parity with the official PyTorch VGGT (tiny golden), chunking invariance, naming, validation."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from httm_jax.weights import keys as weights
from httm_jax.models.dpt_head import DPTHead, DPTHeadConfig, uv_pos_embed
from httm_jax.models.track_head import TrackHeadConfig
from httm_jax.models.vggt import VGGTConfig
from httm_jax.weights.config import read_config
from httm_jax.models.resize import align_corners_matrix, resize_bilinear_align_corners

PATCH_START = 5


@pytest.fixture(scope="module")
def tiny(fixtures_dir):
    cfg = json.loads((fixtures_dir / "tiny" / "config.json").read_text())["dpt"]
    kw = dict(dim_in=cfg["dim_in"], features=cfg["features"], out_channels=tuple(cfg["out_channels"]),
              intermediate_layer_idx=tuple(cfg["intermediate_layer_idx"]))
    case = dict(np.load(fixtures_dir / "tiny" / "case_crop.npz"))
    assert int(case["patch_start_idx"]) == PATCH_START
    images = jnp.asarray(case["images"].transpose(0, 1, 3, 4, 2))  # torch [B,S,3,H,W] -> [B,S,H,W,3]
    tokens = {i: jnp.asarray(case[f"aggregator_layer{i}"]) for i in kw["intermediate_layer_idx"]}
    vggt = read_config(fixtures_dir / "tiny" / "config.json")  # the heads' recipes
    return dict(kw=kw, vggt=vggt, case=case, images=images, tokens=tokens,
                state=load_file(str(fixtures_dir / "tiny" / "weights.safetensors")))


def _abstract(cfg, tokens, images):
    model = DPTHead(cfg)
    return model, jax.eval_shape(functools.partial(model.init, patch_start_idx=PATCH_START),
                                 jax.random.PRNGKey(0), tokens, images)


def _load(tiny, cfg, prefix):
    model, target = _abstract(cfg, tiny["tokens"], tiny["images"])
    sd = {k[len(prefix):]: v for k, v in tiny["state"].items() if k.startswith(prefix)}
    assert sd, prefix
    params = weights.convert_tensors(sd, weights.key_mapping(target, {k: v.shape for k, v in sd.items()}))
    return model, {"params": params}


@functools.lru_cache(maxsize=None)
def _jitted(model):
    return jax.jit(model.apply, static_argnums=(3, 4))


def _run(model, params, tiny, chunk=8):
    return _jitted(model)(params, tiny["tokens"], tiny["images"], PATCH_START, chunk)


@pytest.fixture(scope="module")
def depth(tiny):
    model, params = _load(tiny, tiny["vggt"].depth_head_config(), "depth_head.")
    return model, params, _run(model, params, tiny)


def _check_close(out, golden, name):
    # Tolerance: fp32 with highest matmul precision. The port reorders the same fp32 sums (convs, einsum
    # resizes), so errors are a few ulps times the depth of the network: measured ~1e-6 relative to the
    # map's max. 2e-5 of the max (abs) + 1e-4 (rel) leaves headroom over the golden README's ~1e-4 while
    # still catching any porting mistake (a wrong resize or a missing relu moves values by >1e-2).
    out = np.asarray(out)
    assert out.shape == golden.shape, (name, out.shape, golden.shape)
    scale = float(np.abs(golden).max())
    np.testing.assert_allclose(out, golden, rtol=1e-4, atol=2e-5 * scale, err_msg=name)


def test_depth_head_matches_golden(tiny, depth):
    _, _, (d, conf) = depth
    _check_close(d, tiny["case"]["depth"], "depth")  # [1,4,140,182,1]
    _check_close(conf, tiny["case"]["depth_conf"], "depth_conf")  # [1,4,140,182]


def test_point_head_matches_golden(tiny):
    model, params = _load(tiny, tiny["vggt"].point_head_config(), "point_head.")
    pts, conf = _run(model, params, tiny)
    _check_close(pts, tiny["case"]["world_points"], "world_points")  # [1,4,140,182,3]
    _check_close(conf, tiny["case"]["world_points_conf"], "world_points_conf")


@pytest.mark.parametrize("chunk", [1, 3, None])
def test_frames_chunk_does_not_change_results(tiny, depth, chunk):
    # S=4: chunk 1 -> 4 scan steps; 3 -> 2 steps, the ragged last one overlapping; None -> one pass (as 8).
    model, params, (d8, c8) = depth
    d, c = _run(model, params, tiny, chunk)
    # Same per-frame arithmetic; only the conv batch size differs, so allow a couple of ulps.
    np.testing.assert_allclose(np.asarray(d), np.asarray(d8), rtol=1e-6, atol=0)
    np.testing.assert_allclose(np.asarray(c), np.asarray(c8), rtol=1e-6, atol=0)


def test_kept_layers_buffer_input(tiny, depth):
    """The aggregator's output (`KeptLayers`, given in shuffled order: a pytree in layer order) gives the dict
    input's result exactly, read chunk by chunk (chunks of 3 of the 4 frames: the ragged last chunk overlaps;
    the one-chunk path runs in every model test)."""
    chunk = 3
    from httm_jax.models.kept import KeptLayers

    model, params, _ = depth
    layers = sorted(tiny["tokens"])
    kept = KeptLayers({layer: jnp.asarray(tiny["tokens"][layer]) for layer in reversed(layers)})
    shape = tuple(tiny["tokens"][layers[0]].shape)
    assert list(kept) == layers and len(kept) == 4 and kept.layer_shape(layers[0]) == shape
    leaves, tree = jax.tree_util.tree_flatten(kept)
    assert list(jax.tree_util.tree_unflatten(tree, leaves)) == layers and len(leaves) == 4
    np.testing.assert_array_equal(np.asarray(kept.frames(layers[1], 2, 2)),
                                  np.asarray(tiny["tokens"][layers[1]].reshape(-1, *shape[2:])[2:4]))
    np.testing.assert_array_equal(np.asarray(kept.tokens(layers[2], 0, 1)),
                                  np.asarray(tiny["tokens"][layers[2]][:, :, :1]))
    ref = _run(model, params, tiny, chunk)
    got = jax.jit(model.apply, static_argnums=(3, 4))(params, kept, tiny["images"], PATCH_START, chunk)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # three layers in shuffled slots of a buffer (as the depth loop writes them), one of its own
    slot_of = {layer: i for layer, i in zip(layers[:3], (2, 0, 1))}
    buf = jnp.zeros((3,) + shape, jnp.float32)
    for layer, i in slot_of.items():
        buf = buf.at[i].set(tiny["tokens"][layer])
    mixed = KeptLayers({layers[3]: jnp.asarray(tiny["tokens"][layers[3]])}, buf, slot_of)
    assert list(mixed) == layers and mixed.layer_shape() == shape
    np.testing.assert_array_equal(np.asarray(mixed.frames(layers[0], 1, 2)),
                                  np.asarray(tiny["tokens"][layers[0]].reshape(-1, *shape[2:])[1:3]))
    got = jax.jit(model.apply, static_argnums=(3, 4))(params, mixed, tiny["images"], PATCH_START, chunk)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="lacks layer"):
        model.apply(params, KeptLayers({layers[0]: kept[layers[0]]}), tiny["images"], PATCH_START, chunk)


def test_list_input_and_chunked_init(tiny, depth):
    # The reference's list of every layer is accepted; init under the chunked scan gives the same tree.
    model, params, (d8, _) = depth
    layers = [tiny["tokens"].get(i, jnp.zeros_like(tiny["tokens"][0])) for i in range(6)]
    d, _ = model.apply(params, layers, tiny["images"], PATCH_START, 3)
    np.testing.assert_allclose(np.asarray(d), np.asarray(d8), rtol=1e-6, atol=0)
    shapes = jax.eval_shape(functools.partial(model.init, patch_start_idx=PATCH_START, frames_chunk=3),
                            jax.random.PRNGKey(0), tiny["tokens"], tiny["images"])
    assert jax.tree.map(lambda a: a.shape, shapes) == jax.tree.map(lambda a: a.shape, params)


def test_feature_only_smoke(tiny):
    cfg = TrackHeadConfig(dim_in=tiny["kw"]["dim_in"], features=32, out_channels=tiny["kw"]["out_channels"],
                          intermediate_layer_idx=tiny["kw"]["intermediate_layer_idx"]).feature_extractor_config()
    assert cfg.feature_only and cfg.down_ratio == 2 and not cfg.pos_embed
    model, params = _load(tiny, cfg, "track_head.feature_extractor.")
    feats = _run(model, params, tiny, 8)
    assert feats.shape == (1, 4, 70, 91, 32)  # [B, S, H/2, W/2, features]
    f = np.asarray(feats)
    assert np.isfinite(f).all() and f.std() > 1e-3
    # frames are independent: permuting frames permutes features
    perm = np.array([2, 0, 3, 1])
    toks = {k: v[:, perm] for k, v in tiny["tokens"].items()}
    fp = _jitted(model)(params, toks, tiny["images"], PATCH_START, 3)
    np.testing.assert_allclose(np.asarray(fp), f[:, perm], rtol=1e-6, atol=1e-6 * np.abs(f).max())


@pytest.mark.parametrize("prefix,make", [
    ("depth_head.", lambda: VGGTConfig().depth_head_config()),
    ("point_head.", lambda: VGGTConfig().point_head_config()),
    ("track_head.feature_extractor.", lambda: TrackHeadConfig().feature_extractor_config()),
])
def test_vggt_1b_naming(fixtures_dir, prefix, make):
    keys = json.loads((fixtures_dir / "vggt_1b_keys.json").read_text())
    shapes = {k[len(prefix):]: tuple(v) for k, v in keys.items() if k.startswith(prefix)}
    assert len(shapes) > 50
    cfg = make()  # VGGT-1B defaults: dim_in 2048, layers (4, 11, 17, 23)
    toks = {i: jax.ShapeDtypeStruct((1, 1, PATCH_START + 4, 2048), jnp.float32)
            for i in cfg.intermediate_layer_idx}
    _, target = _abstract(cfg, toks, jax.ShapeDtypeStruct((1, 1, 28, 28, 3), jnp.float32))
    mapping = weights.key_mapping(target, shapes)  # raises on any missing / unexpected / mis-shaped key
    assert len(mapping) == len(shapes)


def test_resize_matches_pointwise_formula():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 5, 7, 3)).astype(np.float32)

    def naive(x, oh, ow):  # direct align_corners=True bilinear, one output pixel at a time
        n, h, w, c = x.shape
        out = np.zeros((n, oh, ow, c), np.float64)
        for i in range(oh):
            sy = i * (h - 1) / (oh - 1) if oh > 1 else 0.0
            y0 = min(int(np.floor(sy)), h - 1); y1 = min(y0 + 1, h - 1); fy = sy - y0
            for j in range(ow):
                sx = j * (w - 1) / (ow - 1) if ow > 1 else 0.0
                x0 = min(int(np.floor(sx)), w - 1); x1 = min(x0 + 1, w - 1); fx = sx - x0
                out[:, i, j] = ((1 - fy) * ((1 - fx) * x[:, y0, x0] + fx * x[:, y0, x1])
                                + fy * ((1 - fx) * x[:, y1, x0] + fx * x[:, y1, x1]))
        return out

    for size in [(10, 14), (9, 13), (3, 4), (1, 1), (5, 7), (20, 3)]:
        got = np.asarray(resize_bilinear_align_corners(jnp.asarray(x), size))
        np.testing.assert_allclose(got, naive(x, *size), rtol=0, atol=1e-5, err_msg=str(size))
    m = align_corners_matrix(4, 10)
    np.testing.assert_allclose(m.sum(1), 1.0, atol=1e-6)
    assert (np.count_nonzero(m, axis=1) <= 2).all()
    assert m[0, 0] == 1.0 and m[-1, -1] == 1.0  # corners aligned


def test_uv_pos_embed_layout():
    h, w, c, aspect = 3, 5, 8, 5 / 3
    e = uv_pos_embed(h, w, c, aspect)
    assert e.shape == (h, w, c) and e.dtype == np.float32
    # x block (first half) varies along width only, y block along height only
    np.testing.assert_array_equal(e[0, :, : c // 2], e[2, :, : c // 2])
    np.testing.assert_array_equal(e[:, 0, c // 2:], e[:, 4, c // 2:])
    # centre of an odd grid is (0, 0): sin 0 = 0, cos 0 = 1 (times 0.1)
    np.testing.assert_allclose(e[1, 2], 0.1 * np.array([0, 0, 1, 1, 0, 0, 1, 1]), atol=1e-7)
    # first frequency is 1: x coordinate of the right edge = a / sqrt(a^2 + 1) * (w - 1) / w
    xr = aspect / np.sqrt(aspect ** 2 + 1) * (w - 1) / w
    np.testing.assert_allclose(e[0, -1, 0], 0.1 * np.sin(xr), rtol=1e-6)


def test_config_validation():
    base = dict(dim_in=128, features=32, out_channels=(16, 32, 64, 64), intermediate_layer_idx=(0, 2, 3, 5))
    cfg = DPTHeadConfig(**{**base, "out_channels": [16, 32, 64, 64]})
    assert cfg.out_channels == (16, 32, 64, 64) and hash(cfg)  # lists become tuples: hashable, jit-static
    with pytest.raises(ValueError, match="activation"):
        DPTHeadConfig(**base, activation="softplus")
    with pytest.raises(ValueError, match="conf_activation"):
        DPTHeadConfig(**base, conf_activation="exp")
    with pytest.raises(ValueError, match="exactly 4"):
        DPTHeadConfig(**{**base, "out_channels": (16, 32, 64)})
    with pytest.raises(ValueError, match="divisible by 4"):
        DPTHeadConfig(**{**base, "out_channels": (18, 32, 64, 64)})
    DPTHeadConfig(**{**base, "out_channels": (18, 32, 64, 64)}, pos_embed=False)  # fine without pos-embed
    with pytest.raises(ValueError, match="down_ratio"):
        DPTHeadConfig(**base, down_ratio=0)
    with pytest.raises(ValueError, match="output_dim"):
        DPTHeadConfig(**base, output_dim=1)
    with pytest.raises(ValueError, match="intermediate_layer_idx"):
        DPTHeadConfig(**{**base, "intermediate_layer_idx": (-1, 2, 3, 5)})


def test_call_validation(tiny):
    cfg = tiny["vggt"].depth_head_config()
    model = DPTHead(cfg)
    init = functools.partial(model.init, patch_start_idx=PATCH_START)
    toks = dict(tiny["tokens"])
    del toks[3]
    with pytest.raises(ValueError, match="lacks layer 3"):
        jax.eval_shape(init, jax.random.PRNGKey(0), toks, tiny["images"])
    with pytest.raises(ValueError, match="expected"):  # image size disagrees with the token count
        jax.eval_shape(init, jax.random.PRNGKey(0), tiny["tokens"], tiny["images"][:, :, :126])
    with pytest.raises(ValueError, match="channels-last"):
        jax.eval_shape(init, jax.random.PRNGKey(0), tiny["tokens"], tiny["images"][0])
    with pytest.raises(ValueError, match="static"):
        jax.eval_shape(model.init, jax.random.PRNGKey(0), tiny["tokens"], tiny["images"], PATCH_START)
    with pytest.raises(ValueError, match="frames_chunk"):
        jax.eval_shape(functools.partial(model.init, patch_start_idx=PATCH_START, frames_chunk=0),
                       jax.random.PRNGKey(0), tiny["tokens"], tiny["images"])
