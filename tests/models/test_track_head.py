"""Track head: parity with the PyTorch VGGT golden outputs (tiny config), checkpoint naming, input checks."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from httm_jax.models.track_head import TrackHead, TrackHeadConfig
from httm_jax.models.track_utils import bilinear_sample, corr_offsets, sample_correlation
from httm_jax.weights.keys import convert_tensors, key_mapping

PREFIX = "track_head."


def _inputs(case):
    tokens = {i: jnp.asarray(case[f"aggregator_layer{i}"]) for i in range(6)}
    images = jnp.asarray(case["images"].transpose(0, 1, 3, 4, 2))  # torch [B,S,3,H,W] -> channels-last
    return tokens, images, int(case["patch_start_idx"]), jnp.asarray(case["query_points"])


def _abstract(model, tokens, images, psi, query):
    return jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), tokens, images, psi, query))["params"]


@pytest.fixture(scope="module")
def tiny(fixtures_dir):
    cfg_json = json.loads((fixtures_dir / "tiny" / "config.json").read_text())
    cfg = TrackHeadConfig.from_dict(dict(cfg_json["track_head"], dim_in=2 * cfg_json["embed_dim"],
                                         patch_size=cfg_json["patch_size"]))
    model = TrackHead(cfg)
    case = dict(np.load(fixtures_dir / "tiny" / "case_crop.npz"))
    tokens, images, psi, query = _inputs(case)
    weights = load_file(str(fixtures_dir / "tiny" / "weights.safetensors"))
    sd = {k[len(PREFIX):]: v for k, v in weights.items() if k.startswith(PREFIX)}
    mapping = key_mapping(_abstract(model, tokens, images, psi, query), {k: v.shape for k, v in sd.items()})
    params = {"params": convert_tensors(sd, mapping)}
    fwd = jax.jit(functools.partial(model.apply, patch_start_idx=psi))
    preds, vis, conf = fwd(params, tokens, images, query_points=query)
    return dict(model=model, params=params, case=case, inputs=(tokens, images, psi, query),
                preds=preds, vis=vis, conf=conf, cfg=cfg)


def test_golden_track_vis_conf(tiny):
    """fp32 parity with torch. Tolerance: the refinement is ill-conditioned, not the port. Iteration 2 embeds
    flows with sin(flow * f), f up to 875 rad/px, so an ulp-level difference in iteration 1's coordinates
    (~1e-5 px) moves those features by ~1e-2. Measured: torch fp32 vs torch fp64 differs by 3e-4 px on the
    track and 2e-5 on vis; this port in fp64 matches torch fp64 to 2e-13 (checked while porting), and in
    fp32 lands 1.4e-4 px / 4e-5 from golden. Bounds below leave ~4x margin over that, and are 1e-3 of the
    coordinate scale, far below what any structural error produces (those move tracks by pixels)."""
    case = tiny["case"]
    assert len(tiny["preds"]) == tiny["cfg"].iters
    track = np.asarray(tiny["preds"][-1])
    assert track.shape == case["track"].shape == (1, 4, 6, 2)
    np.testing.assert_allclose(track, case["track"], rtol=0, atol=6e-4)
    np.testing.assert_allclose(np.asarray(tiny["vis"]), case["vis"], rtol=0, atol=2e-4)
    np.testing.assert_allclose(np.asarray(tiny["conf"]), case["conf"], rtol=0, atol=2e-4)
    # frame 0 is the query frame: its track is the query points, exactly (in every iteration)
    for p in tiny["preds"]:
        np.testing.assert_array_equal(np.asarray(p)[:, 0], case["query_points"])


def test_first_iteration_is_well_conditioned(tiny):
    """The `iters` override: one iteration gives one prediction, equal to the first of the default run
    (the same computation; 1e-5 px allows for XLA fusing the two programs differently)."""
    tokens, images, psi, query = tiny["inputs"]
    fwd = jax.jit(functools.partial(tiny["model"].apply, patch_start_idx=psi, iters=1))
    preds, vis, conf = fwd(tiny["params"], tokens, images, query_points=query)
    assert len(preds) == 1
    np.testing.assert_allclose(np.asarray(preds[0]), np.asarray(tiny["preds"][0]), rtol=0, atol=1e-5)
    assert vis.shape == conf.shape == (1, 4, 6)
    assert np.all((np.asarray(vis) > 0) & (np.asarray(vis) < 1))


def test_bad_query_points(tiny):
    tokens, images, psi, query = tiny["inputs"]
    model, params = tiny["model"], tiny["params"]
    for bad, msg in [(query[0], "add the batch axis"), (query[..., :1], r"\[B, N, 2\]"),
                     (jnp.concatenate([query, query]), "B=1"), (query[:, :0], "no points")]:
        with pytest.raises(ValueError, match=msg):
            model.apply(params, tokens, images, psi, bad)


def test_too_small_for_pyramid():
    model = TrackHead(TrackHeadConfig())  # 7 levels: the stride-2 map needs >= 64 px, so >= 128 px images
    tokens = {i: jax.ShapeDtypeStruct((1, 1, 5 + 2 * 3, 2048), jnp.float32) for i in range(24)}
    images = jax.ShapeDtypeStruct((1, 1, 28, 42, 3), jnp.float32)
    query = jax.ShapeDtypeStruct((1, 3, 2), jnp.float32)
    with pytest.raises(ValueError, match="too small for a 7-level"):
        jax.eval_shape(lambda t, i, q: model.init(jax.random.PRNGKey(0), t, i, 5, q), tokens, images, query)


def test_1b_naming(fixtures_dir):
    """Every track_head.* key of the real VGGT-1B checkpoint lands on the 1B-config TrackHead, shapes included."""
    keys = json.loads((fixtures_dir / "vggt_1b_keys.json").read_text())
    shapes = {k[len(PREFIX):]: tuple(v) for k, v in keys.items() if k.startswith(PREFIX)}
    assert len(shapes) > 300
    model = TrackHead(TrackHeadConfig())
    b, s, h, w = 1, 2, 140, 182  # abstract (no compute); the 7-level pyramid needs >= 128 px
    tokens = {i: jax.ShapeDtypeStruct((b, s, 5 + (h // 14) * (w // 14), 2048), jnp.float32) for i in range(24)}
    images = jax.ShapeDtypeStruct((b, s, h, w, 3), jnp.float32)
    query = jax.ShapeDtypeStruct((b, 3, 2), jnp.float32)
    abstract = jax.eval_shape(lambda t, i, q: model.init(jax.random.PRNGKey(0), t, i, 5, q), tokens, images, query)
    mapping = key_mapping(abstract["params"], shapes)
    assert len(mapping) == len(shapes)
    n_params = sum(int(np.prod(v)) for v in shapes.values())
    assert n_params == sum(x.size for x in jax.tree_util.tree_leaves(abstract["params"]))


def _torch_style_grid_sample(img, x, y, padding):
    """Reference bilinear sampling written point by point (numpy, slow, obvious)."""
    h, w = img.shape[:2]
    if padding == "border":
        x, y = np.clip(x, 0, w - 1), np.clip(y, 0, h - 1)
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    out = np.zeros(img.shape[2:])
    for xi, yi in [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)]:
        wgt = (1 - abs(x - xi)) * (1 - abs(y - yi))
        if 0 <= xi < w and 0 <= yi < h:
            out += wgt * img[yi, xi]
    return out


@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_bilinear_sample(padding):
    rng = np.random.default_rng(0)
    img = rng.normal(size=(5, 7, 3)).astype(np.float32)
    pts = np.concatenate([rng.uniform(-2, 9, size=(40, 2)), [[0, 0], [6, 4], [6.0, 1.5], [-0.5, 4], [3, 4.5]]])
    pts = pts.astype(np.float32)
    got = np.asarray(bilinear_sample(jnp.asarray(img), jnp.asarray(pts), padding))
    want = np.stack([_torch_style_grid_sample(img, x, y, padding) for x, y in pts])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="padding"):
        bilinear_sample(jnp.asarray(img), jnp.asarray(pts), "reflect")


@pytest.mark.parametrize("h,w", [(9, 11), (4, 5)])
def test_sample_correlation(h, w):
    """Both paths (sample-then-dot on fine maps, full volume on coarse ones) equal the definition:
    the volume <target, fmap> / sqrt(C), bilinearly sampled with zero padding on a dx-major window."""
    rng = np.random.default_rng(1)
    b, s, n, c, r = 1, 2, 5, 2, 2
    k = (2 * r + 1) ** 2
    assert (k * c < h * w) == (h == 9)  # (9, 11) takes the sample-then-dot path, (4, 5) the volume path
    targets = rng.normal(size=(b, s, n, c)).astype(np.float32)
    fmap = rng.normal(size=(b, s, h, w, c)).astype(np.float32)
    cent = rng.uniform(-1, w + 1, size=(b, s, n, 2)).astype(np.float32)
    got = np.asarray(sample_correlation(jnp.asarray(targets), jnp.asarray(fmap), jnp.asarray(cent), r))
    vol = np.einsum("bsnc,bshwc->bsnhw", targets, fmap) / np.sqrt(c)
    off = corr_offsets(r)
    assert tuple(off[1]) == (-r, -r + 1)  # dx-major: entry 1 is (dx=-r, dy=-r+1)
    want = np.zeros((b, s, n, k))
    for si in range(s):
        for ni in range(n):
            for ki, (dx, dy) in enumerate(off):
                x, y = cent[0, si, ni] + (dx, dy)
                want[0, si, ni, ki] = _torch_style_grid_sample(vol[0, si, ni][..., None], x, y, "zeros")[0]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


def test_config_validation():
    with pytest.raises(ValueError, match="num_heads"):
        TrackHeadConfig(hidden_size=100, num_heads=8)
    with pytest.raises(ValueError, match="unknown TrackHeadConfig keys"):
        TrackHeadConfig.from_dict({"feature": 3})
    cfg = TrackHeadConfig.from_dict({"out_channels": [1, 2, 3, 4]})
    assert cfg.out_channels == (1, 2, 3, 4) and hash(cfg)
