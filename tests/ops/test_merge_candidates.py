"""Issue 17 candidates beyond the paper: their semantics on tiny shapes.

- top-r (dst_ratio): the kept count equals the paper's, the unmerged src are exactly the least similar ones,
  and they stay exact (with unmerged keys their output rows equal dense attention's);
- 2D spatial tiles (spatial_tile): the tile order, equivalence with row-major blocks on the tile-ordered
  sequence, and a full-width tile reproducing row-major blocks bit for bit;
- the per-layer ratio schedule (VGGTConfig.merge_schedule): validation, the per-layer configs, the scan runs,
  and a constant schedule equal to no schedule.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from httm_jax import HTTMConfig
from httm_jax.models.aggregator import segments
from httm_jax.models.vggt import VGGTConfig
from httm_jax.weights.config import read_config
from httm_jax.ops import reorder as ro
from httm_jax.ops.attention import dense_attention
from httm_jax.ops.config import keep_fractions, with_keep_fractions
from httm_jax.ops.httm import httm_attention, httm_match, httm_plan
from httm_jax.ops.matching import match_blocks, select_dst, top_r_assign, top_r_dst_plan


def qkv(s, p, h=2, e=8, seed=0):
    rng = np.random.default_rng(seed)
    return tuple(jnp.asarray(rng.normal(size=(1, h, s * p, e)), jnp.float32) for _ in range(3))


# ------------------------------------------------------------------------------------------------ top-r


def test_dst_ratio_validation():
    for bad in (0.0, -0.1, 1.5, True, "0.5"):
        with pytest.raises(ValueError, match="dst_ratio"):
            HTTMConfig(dst_ratio=bad)
    assert HTTMConfig().dst_ratio == 1.0


@pytest.mark.parametrize("anchor", [False, True])
def test_top_r_plan_keeps_the_paper_count(anchor):
    nb, n = 3, 24
    valid = np.ones((nb, n), bool)
    frame0 = np.zeros((nb, n), bool)
    frame0[0, :8] = True
    ids = np.arange(nb)
    paper = select_dst(valid, frame0, ids, merge_ratio=0.75, anchor=anchor)
    top = top_r_dst_plan(valid, frame0, ids, merge_ratio=0.75, dst_ratio=0.5, anchor=anchor)
    np.testing.assert_array_equal(top.clusters.num_clusters, paper.num_clusters)
    np.testing.assert_array_equal(top.match.num_clusters + top.unmerged, paper.num_clusters)
    assert (top.match.num_clusters < paper.num_clusters).all()
    assert (top.unmerged > 0).all()


def test_top_r_assign_unmerges_the_least_similar():
    rng = np.random.default_rng(1)
    nb, n, e = 2, 20, 6
    valid = np.ones((nb, n), bool)
    top = top_r_dst_plan(valid, np.zeros((nb, n), bool), np.arange(nb), merge_ratio=0.6, dst_ratio=0.5,
                         anchor=False)
    x = jnp.asarray(rng.normal(size=(3, nb, n, e)), jnp.float32)
    a0, s0 = match_blocks(x, top.match)
    a, s = top_r_assign(a0, s0, top)
    a, s, a0, s0 = map(np.asarray, (a, s, a0, s0))
    src = top.match.dst_id < 0
    for g in range(3):
        for b in range(nb):
            u = int(top.unmerged[b])
            c = int(top.match.num_clusters[b])
            moved = src[b] & (a[g, b] >= c)
            assert moved.sum() == u
            # the moved src are the u lowest scores among the block's src
            thr = np.sort(s0[g, b][src[b]])[u - 1]
            assert (s0[g, b][moved] <= thr).all() and (s0[g, b][src[b] & ~moved] >= thr).all()
            # own clusters c .. c+u-1, each used once; everything else keeps its match
            np.testing.assert_array_equal(np.sort(a[g, b][moved]), np.arange(c, c + u))
            np.testing.assert_array_equal(a[g, b][~moved], a0[g, b][~moved])
            assert (s[g, b][moved] == 1.0).all()
            assert len(np.unique(a[g, b])) == c + u   # kept count: the paper's


@pytest.mark.slow
def test_top_r_attention_same_kept_count_and_exact_unmerged_rows():
    s_, p_ = 2, 5 + 24
    q, k, v = qkv(s_, p_)
    base = HTTMConfig(spatial_block=12, temporal_block=2, q_merge_ratio=0.75, q_outlier_ratio=0.0,
                      kv_merge_ratio=0.0, first_frame_anchor=False)
    top = dataclasses.replace(base, dst_ratio=0.5)
    _, st0 = httm_attention(q, k, v, num_frames=s_, config=base, return_stats=True)
    out, st = httm_attention(q, k, v, num_frames=s_, config=top, return_stats=True)
    np.testing.assert_array_equal(np.asarray(st["q_kept"]), np.asarray(st0["q_kept"]))
    np.testing.assert_array_equal(np.asarray(st["k_kept"]), np.asarray(st0["k_kept"]))
    # unmerged query rows are exact: with every key kept their outputs equal dense attention's
    plan = httm_plan(s_, p_, 2, top)
    m = httm_match(q, k, num_frames=s_, config=top)
    dense = np.asarray(dense_attention(q, k, v))
    out = np.asarray(out)
    checked = 0
    for c, cls in enumerate(plan.classes):
        pos = ro.class_positions(plan.reorder, cls)                                  # [nb, n]
        own = np.asarray(m.q_assign[c]) >= plan.q_top_r[c].match.num_clusters[:, None]
        for hd in range(2):
            p = pos[own[0, hd]]
            np.testing.assert_allclose(out[0, hd, p], dense[0, hd, p], rtol=1e-5, atol=1e-6)
            checked += p.size
    assert checked > 0


# ------------------------------------------------------------------------------------------------ 2D tiles


def test_tile_order():
    order = ro.tile_order(4, 6, (2, 3))
    np.testing.assert_array_equal(order[:6], [0, 1, 2, 6, 7, 8])
    np.testing.assert_array_equal(order[6:12], [3, 4, 5, 9, 10, 11])
    ragged = ro.tile_order(5, 7, (2, 3))                 # a bottom row and a right column left over
    np.testing.assert_array_equal(np.sort(ragged), np.arange(35))
    np.testing.assert_array_equal(ragged[:6], [0, 1, 2, 7, 8, 9])
    np.testing.assert_array_equal(ragged[24:31], [28, 29, 30, 31, 32, 33, 34])   # the bottom strip
    np.testing.assert_array_equal(ragged[31:], [6, 13, 20, 27])                   # the right strip


def test_spatial_tile_validation_and_errors():
    with pytest.raises(ValueError, match="spatial_tile"):
        HTTMConfig(spatial_tile=(8,))
    with pytest.raises(ValueError, match="spatial_tile"):
        HTTMConfig(spatial_tile=(0, 4))
    cfg = HTTMConfig(spatial_tile=(2, 3), temporal_block=2)
    q, k, v = qkv(2, 5 + 24)
    with pytest.raises(ValueError, match="patch_hw"):
        httm_attention(q, k, v, num_frames=2, config=cfg)
    with pytest.raises(ValueError, match="holds 20 patches"):
        httm_attention(q, k, v, num_frames=2, config=cfg, patch_hw=(4, 5))
    with pytest.raises(ValueError, match="applied by httm_attention"):
        httm_match(q, k, num_frames=2, config=cfg)


@pytest.mark.slow
def test_spatial_tile_is_row_major_blocks_on_the_tile_order():
    # jitted (op-by-op dispatch of the eager calls took a minute); equal up to float rounding: the two programs
    # see permuted inputs, so XLA may order their reductions differently
    # (a wrapper: a jit of httm_attention itself would share its trace cache with other tests' jits of it)
    attention = jax.jit(lambda q, k, v, num_frames, config, patch_hw=None: httm_attention(
        q, k, v, num_frames=num_frames, config=config, patch_hw=patch_hw),
        static_argnames=("num_frames", "config", "patch_hw"))
    s_, hw = 3, (5, 7)
    q, k, v = qkv(s_, 5 + 35)
    tiled = HTTMConfig(spatial_tile=(2, 3), temporal_block=2)
    inner = HTTMConfig(spatial_block=6, temporal_block=2)
    order = ro.tile_order(*hw, (2, 3))
    got = attention(q, k, v, num_frames=s_, config=tiled, patch_hw=hw)
    perm = [ro.permute_patches(x, order, s_, 5) for x in (q, k, v)]
    want = attention(*perm, num_frames=s_, config=inner)
    inv = ro.sequence_inverse(order, s_, 5)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want)[:, :, inv], rtol=0, atol=1e-6)
    # a tile of whole rows is the row-major layout itself
    rows = attention(q, k, v, num_frames=s_, config=HTTMConfig(spatial_tile=(2, 7), temporal_block=2),
                     patch_hw=hw)
    plain = attention(q, k, v, num_frames=s_, config=HTTMConfig(spatial_block=14, temporal_block=2))
    np.testing.assert_allclose(np.asarray(rows), np.asarray(plain), rtol=0, atol=1e-6)


# ------------------------------------------------------------------------------------------------ schedule


def test_keep_fractions_round_trip():
    assert keep_fractions(HTTMConfig()) == pytest.approx((0.2, 0.3))
    c = with_keep_fractions(HTTMConfig(), 0.15, 0.25)
    assert keep_fractions(c) == pytest.approx((0.15, 0.25))
    assert c.q_outlier_ratio == pytest.approx(0.075)   # the paper's half-and-half split
    with pytest.raises(ValueError, match="kept fraction"):
        with_keep_fractions(HTTMConfig(), 0.0, 0.3)


NO_DPT = dict(enable_depth=False, enable_point=False, enable_track=False)  # a 4-layer model without the heads


def test_schedule_validation_and_layer_configs():
    sch = ((0.2, 0.3),) * 2 + ((0.1, 0.2),) * 2
    with pytest.raises(ValueError, match="needs merge=HTTMConfig"):
        VGGTConfig(depth=4, **NO_DPT, merge_schedule=sch)
    with pytest.raises(ValueError, match="4 \\(q, kv\\) pairs"):
        VGGTConfig(depth=4, **NO_DPT, merge=HTTMConfig(), merge_schedule=sch[:3])
    with pytest.raises(ValueError, match="kept fraction"):
        VGGTConfig(depth=4, **NO_DPT, merge=HTTMConfig(), merge_schedule=sch[:3] + ((0.0, 0.3),))
    cfg = VGGTConfig(depth=4, **NO_DPT, merge=HTTMConfig(), merge_schedule=sch, merge_layers=(0, 2, 3))
    layers = [cfg.layer_merge(i) for i in range(4)]
    assert layers[1] is None
    assert keep_fractions(layers[0]) == pytest.approx((0.2, 0.3))
    assert keep_fractions(layers[2]) == pytest.approx((0.1, 0.2))
    assert layers[2] == layers[3]
    assert segments(4, tuple(layers)) == [(0, 1), (1, 2), (2, 4)]
    assert VGGTConfig.from_dict(cfg.to_dict()) == cfg


@pytest.fixture(scope="module")
def tiny_agg(fixtures_dir):
    from safetensors.numpy import load_file

    from httm_jax.weights.keys import from_torch_state_dict

    cfg = read_config(fixtures_dir / "tiny" / "config.json", enable_depth=False,
                                         enable_point=False, enable_track=False)
    sd = {k: v for k, v in load_file(str(fixtures_dir / "tiny" / "weights.safetensors")).items()
          if k.startswith(("aggregator.", "camera_head."))}
    params = {"params": from_torch_state_dict(sd, cfg)["params"]["aggregator"]}
    images = np.random.default_rng(0).uniform(size=(1, 3, 56, 70, 3)).astype(np.float32)
    return cfg, params, images


@pytest.mark.slow
def test_schedule_in_the_aggregator(tiny_agg):
    from httm_jax.models.aggregator import Aggregator

    cfg, params, images = tiny_agg
    base = HTTMConfig(spatial_block=8, temporal_block=2)
    last = (cfg.depth - 1,)

    def run(c):
        return jax.jit(Aggregator(c, last, collect_stats=True).apply)(params, images)

    plain, st0 = run(dataclasses.replace(cfg, merge=base))
    const, st1 = run(dataclasses.replace(cfg, merge=base, merge_schedule=((0.2, 0.3),) * cfg.depth))
    np.testing.assert_array_equal(np.asarray(plain[last[0]]), np.asarray(const[last[0]]))
    sch = ((0.5, 0.6),) * 3 + ((0.2, 0.3),) * (cfg.depth - 3)
    _, st2 = run(dataclasses.replace(cfg, merge=base, merge_schedule=sch))
    np.testing.assert_array_equal(np.asarray(st2["layer"]), np.arange(cfg.depth))
    k0 = np.asarray(st0["k_kept"])[:, 0, 0]
    k2 = np.asarray(st2["k_kept"])[:, 0, 0]
    assert (k2[:3] > k0[:3]).all() and (k2[3:] == k0[3:]).all()


@pytest.mark.slow
def test_schedule_in_the_model(fixtures_dir, tiny_agg):
    """VGGT hands its global-attention strategy down to the aggregator: the per-layer schedule must survive
    that (it was once dropped there, every layer then ran `merge`)."""
    from safetensors.numpy import load_file

    from httm_jax.models.vggt import VGGT
    from httm_jax.weights.keys import from_torch_state_dict

    cfg, _, images = tiny_agg
    sd = {k: v for k, v in load_file(str(fixtures_dir / "tiny" / "weights.safetensors")).items()
          if k.startswith(("aggregator.", "camera_head."))}
    params = from_torch_state_dict(sd, cfg)
    base = HTTMConfig(spatial_block=8, temporal_block=2)
    sch = ((0.5, 0.6),) * 3 + ((0.2, 0.3),) * (cfg.depth - 3)
    c = dataclasses.replace(cfg, merge=base, merge_schedule=sch)
    st = jax.jit(lambda p, x: VGGT(c).apply(p, x, return_stats=True))(params, images)["merge_stats"]
    k = np.asarray(st["k_kept"])[:, 0, 0]
    assert (k[:3] > k[3:].max()).all() and len(set(k[3:].tolist())) == 1
