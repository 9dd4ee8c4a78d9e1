"""Plain-numpy references of every HTTM step (reorder, matching, aggregation, quantile mask, unmerge) and of
FastVGGT, written from docs/HTTM.md with loops, compared with the jitted ops on small ragged cases:
tokens per frame not a multiple of n_s, frames not a multiple of n_t, S < n_t, S = 1.

Tolerances: fp32 ops against float64 numpy; 2e-5 absolute on attention outputs (O(1) values, sums of a
few hundred fp32 terms), 1e-5 on means / deviations.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from httm_jax.ops import FastVGGTConfig, HTTMConfig
from httm_jax.ops import aggregate as agg
from httm_jax.ops import fastvggt as fv
from httm_jax.ops import httm as ht
from httm_jax.ops import matching as mt
from httm_jax.ops import reorder as ro

# (S, P, n_s, n_t, num_special): ragged spatial and temporal blocks, S < n_t, S = 1
CASES = [
    (7, 23, 4, 3, 5),    # 18 patches -> blocks of 4,4,4,4,2; groups of 3,3,1
    (2, 16, 4, 5, 5),    # S < n_t: n_t clipped to 2
    (1, 14, 4, 3, 5),    # S = 1
    (5, 11, 3, 2, 2),    # 9 patches in 3 full blocks; groups 2,2,1
]
# The whole-HTTM references loop in Python (seconds a case): the fast lane runs the first, most ragged case
WHOLE_CASES = [CASES[0]] + [pytest.param(*c, marks=pytest.mark.slow) for c in CASES[1:]]


def half_up(x):
    return int(math.floor(x + 0.5))


# ------------------------------------------------------------------------------------------ numpy reference


def ref_blocks(S, P, n_s, n_t, nsp):
    """list of blocks (g-major, then spatial j), each an array of original positions, frame-major."""
    n_patch = P - nsp
    n_t = min(n_t, S)
    out = []
    for g0 in range(0, S, n_t):
        for j0 in range(0, n_patch, n_s):
            pos = [f * P + nsp + i for f in range(g0, min(g0 + n_t, S)) for i in range(j0, min(j0 + n_s, n_patch))]
            out.append(np.array(pos))
    return out


def ref_dst(n, ratio, frame0, anchor):
    """dst slots of a block of n real tokens: k strided, then the extra frame-0 anchors."""
    k = max(1, min(n, half_up((1 - ratio) * n)))
    base = [(i * n) // k for i in range(k)]
    extra = [i for i in range(n) if anchor and frame0[i] and i not in base]
    return base + extra


def ref_match(x, dst):
    """x [n, E] float64 -> (assign [n] cluster index, score [n], second-best gap [n])."""
    xn = x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
    sim = xn @ xn[dst].T                                            # [n, d]
    assign = np.argmax(sim, axis=1)
    srt = np.sort(sim, axis=1)
    gap = srt[:, -1] - (srt[:, -2] if sim.shape[1] > 1 else -np.inf)
    score = sim.max(1)
    for c, p in enumerate(dst):
        assign[p], score[p], gap[p] = c, 1.0, np.inf
    return assign, score, gap


def ref_means(x, assign, k, member):
    means = np.zeros((k, x.shape[1]))
    counts = np.zeros(k)
    for i in range(len(assign)):
        if member[i]:
            means[assign[i]] += x[i]
            counts[assign[i]] += 1
    return means / np.maximum(counts, 1)[:, None], counts


def ref_softmax_attn(qv, keys, vals, bias):
    s = qv @ keys.T / math.sqrt(qv.shape[-1]) + bias
    s = s - s.max(-1, keepdims=True)
    p = np.exp(s)
    return (p / p.sum(-1, keepdims=True)) @ vals


def ref_httm(q, k, v, S, cfg):
    """Whole HTTM call in numpy (float64). Returns out [B, H, L, E] and per-head outlier counts [B, H]."""
    q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
    B, H, L, E = q.shape
    P = L // S
    nsp = cfg.num_special_tokens
    blocks = ref_blocks(S, P, cfg.spatial_block, cfg.temporal_block, nsp)
    special = np.array([f * P + i for f in range(S) for i in range(nsp)], int)
    n_patch = S * (P - nsp)
    budget = half_up(cfg.q_outlier_ratio * H * n_patch)
    out = np.zeros_like(q)
    n_out = np.zeros((B, H), int)
    for b in range(B):
        # per head, per block: q clusters and deviations
        qinfo = {}
        devs = []   # (dev, h, block, slot)
        for h in range(H):
            for bi, pos in enumerate(blocks):
                f0 = (pos // P) == 0
                dq = ref_dst(len(pos), cfg.q_merge_ratio, f0, cfg.first_frame_anchor)
                a, _, _ = ref_match(q[b, h, pos], dq)
                means, counts = ref_means(q[b, h, pos], a, len(dq), np.ones(len(pos), bool))
                dev = np.linalg.norm(q[b, h, pos] - means[a], axis=-1)
                dev[counts[a] <= 1] = 0.0
                qinfo[h, bi] = (dq, a)
                devs += [(dev[i], h, bi, i) for i in range(len(pos))]
        # global quantile (paper, step 3): the budget largest positive deviations over all heads, no cap
        cands = sorted([d for d in devs if d[0] > 0], key=lambda d: -d[0])[:budget]
        outlier = {(d[1], d[2], d[3]) for d in cands}
        for h in range(H):
            n_out[b, h] = sum(1 for d in cands if d[1] == h)
            keys = [k[b, h, special]]
            vals = [v[b, h, special]]
            bias = [np.zeros(len(special))]
            qvec = np.zeros((L, E))
            qvec[special] = q[b, h, special]
            for bi, pos in enumerate(blocks):
                f0 = (pos // P) == 0
                dk = ref_dst(len(pos), cfg.kv_merge_ratio, f0, cfg.first_frame_anchor)
                ak, _, _ = ref_match(k[b, h, pos], dk)
                km, kc = ref_means(k[b, h, pos], ak, len(dk), np.ones(len(pos), bool))
                vm, _ = ref_means(v[b, h, pos], ak, len(dk), np.ones(len(pos), bool))
                keys.append(km), vals.append(vm)
                bias.append(np.log(kc) if cfg.proportional_attention else np.zeros(len(dk)))
                dq, a = qinfo[h, bi]
                is_out = np.array([(h, bi, i) in outlier for i in range(len(pos))])
                qm, _ = ref_means(q[b, h, pos], a, len(dq), ~is_out)
                qvec[pos] = np.where(is_out[:, None], q[b, h, pos], qm[a])
            out[b, h] = ref_softmax_attn(qvec, np.concatenate(keys), np.concatenate(vals), np.concatenate(bias))
    return out, n_out


# ------------------------------------------------------------------------------------------------- helpers


def rand(shape, seed):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape).astype(np.float32))


def cfg_of(n_s, n_t, nsp, **kw):
    return HTTMConfig(spatial_block=n_s, temporal_block=n_t, num_special_tokens=nsp, aggregation="xla", **kw)


# ----------------------------------------------------------------------------------------------------- tests


@pytest.mark.parametrize("S,P,n_s,n_t,nsp", CASES)
def test_reorder_matches_reference(S, P, n_s, n_t, nsp):
    ri = ro.temporal_reorder_index(S, P, cfg_of(n_s, n_t, nsp))
    ref = ref_blocks(S, P, n_s, n_t, nsp)
    assert ri.num_blocks == len(ref) and ri.temporal_block == min(n_t, S)
    assert ri.block_slots == min(n_s, P - nsp) * min(n_t, S)
    for b, pos in enumerate(ref):
        np.testing.assert_array_equal(ri.blocks[b][ri.valid[b]], pos)
        assert not ri.valid[b, len(pos):].any()
        np.testing.assert_array_equal(ri.frame0[b][:len(pos)], pos // P == 0)
    # the jitted moves (slices + transposes) hold the same tokens as the index arrays
    x = jnp.arange(S * P, dtype=jnp.int32)[None, :, None]
    parts = [ro.to_blocks(x, ri, c) for c in ro.block_classes(ri)]
    for c, part in zip(ro.block_classes(ri), parts):
        for i, bid in enumerate(c.block_ids):
            np.testing.assert_array_equal(np.asarray(part)[0, i, :, 0], ref[bid])
    back = jax.jit(lambda p, s: ro.from_blocks(p, s, ri))(parts, ro.specials(x, ri))
    np.testing.assert_array_equal(np.asarray(back), np.asarray(x))


@pytest.mark.parametrize("S,P,n_s,n_t,nsp", CASES)
@pytest.mark.parametrize("anchor", [True, False])
def test_matching_matches_reference(S, P, n_s, n_t, nsp, anchor):
    """match_blocks on the padded [num_blocks, n_b] layout (valid mask) == numpy, per head."""
    cfg = cfg_of(n_s, n_t, nsp, first_frame_anchor=anchor)
    ri = ro.temporal_reorder_index(S, P, cfg)
    H, E = 2, 6
    x = rand((1, H, S * P, E), 1)
    plan = mt.select_dst(ri.valid, ri.frame0, np.arange(ri.num_blocks), merge_ratio=0.7, anchor=anchor)
    xb = x[:, :, ri.blocks]                                          # [1, H, nb, n_b, E] padded
    assign, score = jax.jit(lambda a: mt.match_blocks(a, plan, ri.valid))(xb)
    assign, score = np.asarray(assign), np.asarray(score)
    # tiny tiles (several row tiles per block, the last one padded) give the same answer
    a2, s2 = jax.jit(lambda a: mt.match_blocks(a, plan, ri.valid, tile_bytes=16 * plan.max_clusters))(xb)
    np.testing.assert_array_equal(a2, assign)
    np.testing.assert_array_equal(s2, score)
    xs = np.asarray(x, np.float64)
    for b, pos in enumerate(ref_blocks(S, P, n_s, n_t, nsp)):
        dst = ref_dst(len(pos), 0.7, pos // P == 0, anchor)
        np.testing.assert_array_equal(plan.dst_pos[b, :len(dst)], dst)
        assert plan.num_clusters[b] == len(dst)
        for h in range(H):
            a, s, gap = ref_match(xs[0, h, pos], dst)
            got = assign[0, h, b, :len(pos)]
            ok = (got == a) | (gap < 1e-5)
            assert ok.all(), (b, h, got, a)
            np.testing.assert_allclose(score[0, h, b, :len(pos)], s, atol=1e-5)
            assert (assign[0, h, b, len(pos):] == 0).all() and (score[0, h, b, len(pos):] == 0).all()
        if anchor:
            assert set(np.flatnonzero(pos // P == 0)) <= set(dst)


def test_random_dst_is_seeded_and_layout_independent():
    cfg = cfg_of(4, 3, 5, dst_mode="random", seed=3)
    ri = ro.temporal_reorder_index(7, 23, cfg)
    ids = np.arange(ri.num_blocks)
    p1 = mt.select_dst(ri.valid, ri.frame0, ids, merge_ratio=0.5, anchor=False, mode="random", seed=3)
    p2 = mt.select_dst(ri.valid, ri.frame0, ids, merge_ratio=0.5, anchor=False, mode="random", seed=3)
    p3 = mt.select_dst(ri.valid, ri.frame0, ids, merge_ratio=0.5, anchor=False, mode="random", seed=4)
    np.testing.assert_array_equal(p1.dst_pos, p2.dst_pos)
    assert not np.array_equal(p1.dst_pos, p3.dst_pos)
    for b in range(ri.num_blocks):
        n = ri.block_size[b]
        pos = p1.dst_pos[b, :p1.num_clusters[b]]
        assert p1.num_clusters[b] == max(1, half_up(0.5 * n)) and len(set(pos)) == len(pos) and pos.max() < n
    # the class layout used by httm draws the same dst for the same block
    plan = ht.httm_plan(7, 23, 2, cfg)
    for c, cls in enumerate(plan.classes):
        for i, bid in enumerate(cls.block_ids):
            d = plan.q_dst[c]
            np.testing.assert_array_equal(
                np.sort(d.dst_pos[i, d.dst_valid[i]]),
                np.sort(mt.select_dst(ri.valid[bid:bid + 1], ri.frame0[bid:bid + 1], [bid], merge_ratio=0.9,
                                      anchor=True, mode="random", seed=3).dst_pos[0]))


def test_aggregation_matches_reference():
    rng = np.random.default_rng(0)
    G, N, K, E = 5, 17, 6, 4
    x = rng.standard_normal((G, N, E)).astype(np.float32)
    assign = rng.integers(0, K - 1, (G, N)).astype(np.int32)   # cluster K-1 always empty
    assign[:, 0] = 0
    assign[:, 1] = 1
    assign[:, 2:] = np.maximum(assign[:, 2:], 2)               # clusters 0 and 1 are singletons
    valid = rng.random((G, N)) > 0.2
    valid[:, :2] = True
    outlier = (rng.random((G, N)) > 0.7) & valid
    f = jax.jit(lambda x, a, m: agg.cluster_means(x, a, m, K))
    means, counts = f(x, assign, valid)
    dev = jax.jit(agg.deviations)(x, assign, valid, means, counts)
    m2, c2 = jax.jit(lambda x, a, m, o: agg.centroids_without_outliers(x, a, m, o, K))(x, assign, valid, outlier)
    for g in range(G):
        rm, rc = ref_means(x[g].astype(np.float64), assign[g], K, valid[g])
        np.testing.assert_allclose(means[g], rm, atol=1e-5)
        np.testing.assert_array_equal(counts[g], rc)
        assert counts[g, K - 1] == 0 and (means[g, K - 1] == 0).all()
        rd = np.linalg.norm(x[g] - rm[assign[g]], axis=-1)
        rd[~valid[g] | (rc[assign[g]] <= 1)] = 0
        np.testing.assert_allclose(dev[g], rd, atol=1e-5)
        assert (np.asarray(dev[g, :2]) == 0).all()
        rm2, rc2 = ref_means(x[g].astype(np.float64), assign[g], K, valid[g] & ~outlier[g])
        np.testing.assert_allclose(m2[g], rm2, atol=1e-5)
        np.testing.assert_array_equal(c2[g], rc2)
    # bf16 input: sums accumulate in f32
    mb, cb = f(jnp.asarray(x, jnp.bfloat16), assign, valid)
    assert mb.dtype == jnp.float32 and bool(jnp.isfinite(mb).all())
    np.testing.assert_allclose(mb, means, atol=2e-2)


@pytest.mark.parametrize("ratio,skew", [(0.1, 1.0), (0.25, 1.0), (0.1, 50.0)])
def test_quantile_mask_matches_reference(ratio, skew):
    """The budget largest deviations over all heads, however they fall: skew 50 puts every outlier in the
    last head (no per-head cap)."""
    rng = np.random.default_rng(1)
    B, H, M = 2, 4, 50
    scale = (1 + np.arange(H)) * np.where(np.arange(H) == H - 1, skew, 1.0)
    dev = rng.random((B, H, M)).astype(np.float32) * scale[None, :, None]
    dev[:, :, :5] = 0.0                                                                  # singletons
    budget = agg.outlier_budget(ratio, H, M)
    out = jax.jit(lambda d: agg.select_outliers(d, budget))(jnp.asarray(dev))
    for b in range(B):
        flat = [(dev[b, h, i], h, i) for h in range(H) for i in range(M) if dev[b, h, i] > 0]
        top = sorted(flat, key=lambda t: -t[0])[:budget]
        for h in range(H):
            mine = {t[2] for t in top if t[1] == h}
            assert set(np.flatnonzero(np.asarray(out.mask[b, h])).tolist()) == mine
            assert int(out.count[b, h]) == len(mine)
        assert int(out.count[b].sum()) == budget
        # the packed index list: head-major ascending, padded with H * M
        want = sorted(t[1] * M + t[2] for t in top)
        np.testing.assert_array_equal(np.asarray(out.index[b]), want + [H * M] * (out.index.shape[1] - budget))
    if skew > 1:
        assert int(out.count[:, -1].min()) == budget                 # one head holds the whole budget


def test_histogram_quantile_matches_exact():
    """One histogram algorithm (httm_jax.ops.quantile): with distinct deviations, the same selection
    as top_k."""
    rng = np.random.default_rng(2)
    B, H, M = 2, 4, 3000
    dev = jnp.asarray(rng.gamma(2.0, 1.0, (B, H, M)).astype(np.float32))
    budget = agg.outlier_budget(0.1, H, M)
    ex = jax.jit(lambda d: agg.select_outliers(d, budget, "exact"))(dev)
    hi = jax.jit(lambda d: agg.select_outliers(d, budget, "histogram"))(dev)
    np.testing.assert_array_equal(np.asarray(hi.mask), np.asarray(ex.mask))
    np.testing.assert_array_equal(np.asarray(hi.index), np.asarray(ex.index))
    np.testing.assert_array_equal(np.asarray(hi.count).sum(-1), [budget] * B)


@pytest.mark.parametrize("S,P,n_s,n_t,nsp", WHOLE_CASES)
def test_httm_matches_numpy_reference(S, P, n_s, n_t, nsp):
    """Whole call (reorder, matching, aggregation, quantile mask, centroids without outliers, proportional
    attention, unmerge, inverse permutation) against the loop reference."""
    _check_httm(S, P, n_s, n_t, nsp, proportional=True)


@pytest.mark.parametrize("S,P,n_s,n_t,nsp", WHOLE_CASES[:2])
def test_httm_default_non_proportional_matches_numpy_reference(S, P, n_s, n_t, nsp):
    """The default proportional_attention=False against the same reference."""
    _check_httm(S, P, n_s, n_t, nsp, proportional=False)


def test_httm_one_noisy_head_takes_most_outliers():
    """No per-head cap: a head with 4x larger queries holds most of the global budget (reference agrees)."""
    n_out = _check_httm(7, 23, 4, 3, 5, proportional=False, noisy_head=4.0)
    assert (n_out[:, -1] > 0.6 * n_out.sum(-1)).all()


def _check_httm(S, P, n_s, n_t, nsp, proportional, noisy_head=1.0):
    cfg = cfg_of(n_s, n_t, nsp, q_merge_ratio=0.6, kv_merge_ratio=0.5, q_outlier_ratio=0.15,
                 proportional_attention=proportional)
    B, H, E = 2, 3, 8
    q, k, v = (rand((B, H, S * P, E), s) for s in (10, 11, 12))
    q = q.at[:, -1].multiply(noisy_head)
    out, stats = jax.jit(lambda q, k, v: ht.httm_attention(q, k, v, num_frames=S, config=cfg,
                                                           return_stats=True))(q, k, v)
    ref, n_out = ref_httm(q, k, v, S, cfg)
    np.testing.assert_allclose(np.asarray(out), ref, atol=2e-5)
    np.testing.assert_array_equal(np.asarray(stats["outliers"]), n_out)
    return n_out


# ------------------------------------------------------------------ FastVGGT, re-derived from its repository


def ref_fastvggt_layout(S, ph, pw, nsp, cell, pick, random_dst=True):
    """(dst, protected, src) positions as FastVGGT's merging/merge.py builds them: a per-token flag
    sequence (-1 dst, 0 src), frame 0 and every frame's specials dst, each other frame's cell grid pattern
    copied contiguously from its first patch token; protected = int(0.1 N) positions of stride N // that."""
    P = nsp + ph * pw
    N = S * P
    flag = np.zeros(N, int)
    flag[:P] = -1
    cr, cc = cell
    for f in range(1, S):
        flag[f * P:f * P + nsp] = -1
        if random_dst:
            grid = np.zeros((ph // cr * cr, pw // cc * cc), int)
            for y in range(ph // cr):
                for x in range(pw // cc):
                    c = pick[f - 1, y, x]
                    grid[y * cr + c // cc, x * cc + c % cc] = -1
            flag[f * P + nsp:f * P + nsp + grid.size] = grid.reshape(-1)
    n_prot = int(N * 0.1)
    prot = np.arange(0, N, max(1, N // n_prot))[:n_prot]
    return np.flatnonzero(flag == -1), prot, np.flatnonzero(flag == 0)


def bf16(a):
    import ml_dtypes  # noqa: PLC0415 (installed with jax)

    return np.asarray(a, np.float32).astype(ml_dtypes.bfloat16).astype(np.float64)


def ref_fastvggt(q, k, v, x, S, ph, pw, nsp, merge_ratio, pick, random_dst=True):
    """Whole FastVGGT call: bf16 similarity, merge of the r best valid edges, rows cat([unm, dst, protected]),
    unmerge with protected positions written last (their raw rows). Returns (out [B, H, L, E], rows)."""
    dst, prot, src = ref_fastvggt_layout(S, ph, pw, nsp, (2, 2), pick, random_dst)
    B, H, L, E = q.shape
    r = int(L * merge_ratio)
    out = np.zeros((B, H, L, E))
    for b in range(B):
        xn = np.asarray(x[b], np.float32)
        xn = bf16(xn / np.linalg.norm(xn, axis=-1, keepdims=True))
        sim = bf16(xn[src] @ xn[dst].T)                               # bf16 scores
        node_max, node_idx = sim.max(1), sim.argmax(1)
        edges = np.argsort(-node_max, kind="stable")
        valid = [e for e in edges if src[e] not in set(prot.tolist())]
        r_act = min(r, len(valid))
        merged, unm = valid[:r_act], valid[r_act:]
        groups = [[src[e]] for e in unm] + [[d] for d in dst]
        for e in merged:
            groups[len(unm) + node_idx[e]].append(src[e])
        groups += [[p] for p in prot]
        mean = lambda t: np.stack([np.asarray(t, np.float64)[b][:, g].mean(1) for g in groups], 1)  # noqa: E731
        o = np.stack([ref_softmax_attn(a, c, d, 0.0) for a, c, d in zip(mean(q), mean(k), mean(v))])
        for gi, g in enumerate(groups[:len(unm) + len(dst)]):
            out[b][:, g] = o[:, gi:gi + 1]                           # dst cluster rows (src included)
        for j, p in enumerate(prot):
            out[b][:, p] = o[:, len(unm) + len(dst) + j]               # protected: the raw row, written last
    return out, len(groups)


@pytest.mark.parametrize("merge_ratio,random_dst", [(0.9, True), (0.3, True), (0.9, False)])
def test_fastvggt_matches_repository_reference(merge_ratio, random_dst):
    S, ph, pw, nsp = 4, 4, 5, 5
    P = nsp + ph * pw
    L = S * P
    cfg = FastVGGTConfig(merge_ratio=merge_ratio, num_special_tokens=nsp, seed=1, random_dst=random_dst)
    pick = np.random.default_rng(5).integers(0, 4, size=(S - 1, ph // 2, pw // 2))
    plan = fv.fastvggt_plan(S, (ph, pw), cfg, pick)
    dst, prot, src = ref_fastvggt_layout(S, ph, pw, nsp, (2, 2), pick, random_dst)
    np.testing.assert_array_equal(plan.dst_idx, dst)
    np.testing.assert_array_equal(plan.prot_idx, prot)               # dst duplicates included
    np.testing.assert_array_equal(plan.cand_idx, np.setdiff1d(src, prot))
    assert np.intersect1d(prot, dst).size > 0                        # the case the unmerge must handle
    for f in range(1, S):                                            # the contiguous layout: last 4 never dst
        assert not np.isin(f * P + nsp + np.arange(16, 20), dst).any()
        assert np.isin(f * P + nsp + np.arange(16), dst).sum() == (4 if random_dst else 0)
    B, H, E, C = 2, 2, 8, 12
    q, k, v = (rand((B, H, L, E), s) for s in (1, 2, 3))
    x = rand((B, L, C), 4)
    out, st = jax.jit(lambda q, k, v, x: fv.fastvggt_attention(q, k, v, x, num_frames=S, patch_hw=(ph, pw),
                                                               config=cfg, pick=pick, return_stats=True))(q, k, v, x)
    ref, rows = ref_fastvggt(q, k, v, x, S, ph, pw, nsp, merge_ratio, pick, random_dst)
    assert rows == plan.num_rows == int(st["kept"][0])
    np.testing.assert_allclose(np.asarray(out), ref, atol=2e-5)


def test_fastvggt_vggt_shape_row_fraction():
    """At VGGT's 28 x 37 patches and 100 frames the repository keeps about 0.354 L rows (dst 26,484 +
    protected 10,410 of L = 104,100)."""
    plan = fv.fastvggt_plan(100, (28, 37), FastVGGTConfig())
    assert plan.dst_idx.size == 1041 + 99 * (5 + 14 * 18)
    assert plan.prot_idx.size == 10410 and plan.r == plan.cand_idx.size
    assert plan.num_rows == plan.dst_idx.size + plan.prot_idx.size
    assert abs(plan.num_rows / plan.num_tokens - 0.3544) < 1e-3
