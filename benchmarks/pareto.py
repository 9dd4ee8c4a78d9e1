"""Merge quality vs block cost n_b for a grid of (n_s, n_t): the paper's Pareto figure.

On continuous (kitchen, 25 frames) and sparse (room, 8 low-overlap views) real frames, the queries and keys
of the global blocks of the tiny model (tests/fixtures weights) are matched by HTTM for every (n_s, n_t)
of the grid. Merge quality = 10th percentile of the cosine between merged src tokens and their dst (higher
is better); block cost = n_b = n_s * min(n_t, S) tokens per matching block (matching costs O(L * n_b * E)).
Writes a PNG (matplotlib, the `bench` extra) and JSON.

    python3 benchmarks/pareto.py                     # both scenes, the full grid
    python3 benchmarks/pareto.py --spatial 64 128 --temporal 1 4 --scenes room
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

try:
    from benchmarks._common import RESULTS, ROOT, machine, print_table, setup_jax, write_json
    from benchmarks.fidelity import load_frames
except ImportError:  # run as a script: benchmarks/ is sys.path[0]
    from _common import RESULTS, ROOT, machine, print_table, setup_jax, write_json
    from fidelity import load_frames

SCENES = {"kitchen": 25, "room": 8}


def global_qkv(cfg, params, tokens_by_layer, layer: int, frames: int, hw: tuple[int, int]):
    """q, k, v [B, H, S*P, E] that global block `layer` computes from its input (the frame block's output,
    the first half of aggregator layer `layer`)."""
    import jax
    import jax.numpy as jnp
    import flax.linen as nn

    from httm_jax.models.layers import Attention, layer_norm
    from httm_jax.models.rope import grid_positions

    x = tokens_by_layer[layer][..., : cfg.embed_dim]  # [B, S, P, C]
    b, s, p, c = x.shape
    x = x.reshape(b, s * p, c)
    blk = jax.tree_util.tree_map(lambda a: a[layer], params["params"]["aggregator"]["global_blocks"])

    class Norm(nn.Module):
        @nn.compact
        def __call__(self, x):
            return layer_norm("norm1", 1e-5)(x)

    y = Norm().apply({"params": {"norm1": blk["norm1"]}}, x)
    pos = jnp.asarray(np.tile(grid_positions(*hw, 1 + cfg.num_register_tokens), (s, 1)))
    attn = Attention(cfg.num_heads, qk_norm=cfg.qk_norm, rope_freq=float(cfg.rope_freq))
    return attn.apply({"params": blk["attn"]}, y, pos, qkv_only=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    ap.add_argument("--spatial", type=int, nargs="+", default=[32, 64, 128, 256, 512])
    ap.add_argument("--temporal", type=int, nargs="+", default=[1, 2, 4, 8, 16, 30])
    ap.add_argument("--layers", type=int, nargs="+", default=None, help="global layers (default: all read)")
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--out", default=None, help="JSON file or folder (the PNG goes beside it)")
    args = ap.parse_args(argv)

    import jax
    from safetensors.numpy import load_file

    from httm_jax import HTTMConfig
    from httm_jax.models.vggt import VGGT, VGGTConfig
    from httm_jax.ops.httm import httm_attention
    from httm_jax.weights import from_torch_state_dict

    setup_jax("highest")
    tiny = ROOT / "tests" / "fixtures" / "tiny"
    cfg = VGGTConfig.from_reference_json(tiny / "config.json", enable_track=False, enable_camera=False,
                                         enable_point=False)
    sd = {k: v for k, v in load_file(tiny / "weights.safetensors").items()
          if k.split(".")[0] in ("aggregator", "depth_head")}
    params = from_torch_state_dict(sd, cfg)
    rows = []
    for scene in args.scenes:
        n = min(SCENES[scene], args.frames or SCENES[scene])
        images = load_frames(scene, n, args.width)[None]
        hw = (images.shape[2] // cfg.patch_size, images.shape[3] // cfg.patch_size)
        out = jax.jit(lambda p, x: VGGT(cfg).apply(p, x, return_aggregator=True))(params, images)
        layers = args.layers or sorted(out["aggregator"])
        qkvs = {i: global_qkv(cfg, params, out["aggregator"], i, n, hw) for i in layers}
        for ns in args.spatial:
            for nt in sorted({min(t, n) for t in args.temporal}):  # n_t is clipped to S
                hc = HTTMConfig(spatial_block=ns, temporal_block=nt)
                fn = jax.jit(lambda q, k, v, hc=hc: httm_attention(q, k, v, num_frames=n, config=hc,
                                                                  return_stats=True)[1])
                qs, ks = [], []
                for i in layers:
                    st = fn(*qkvs[i])
                    qs.append(float(np.mean(st["q_merge_quality"])))
                    ks.append(float(np.mean(st["k_merge_quality"])))
                rows.append({"scene": scene, "frames": n, "n_s": ns, "n_t": nt, "n_b": ns * nt, "quality_q": float(np.mean(qs)),
                             "quality_k": float(np.mean(ks)), "per_layer_q": qs, "per_layer_k": ks})
                print_table([rows[-1]], ["scene", "n_s", "n_t", "n_b", "quality_q", "quality_k"])
    print_table(rows, ["scene", "n_s", "n_t", "n_b", "quality_q", "quality_k"],
                title="merge quality (p10 cosine, higher is better) vs block size n_b")
    path = write_json({"benchmark": "pareto", "machine": machine(), "args": vars(args), "rows": rows},
                      args.out, "pareto.json")
    plot(rows, path.with_suffix(".png"))


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = sorted({r["scene"] for r in rows})
    fig, axes = plt.subplots(2, len(scenes), figsize=(5.5 * len(scenes), 8), squeeze=False)
    for col, scene in enumerate(scenes):
        sub = [r for r in rows if r["scene"] == scene]
        for row, key in enumerate(("quality_q", "quality_k")):
            ax = axes[row][col]
            for nt in sorted({r["n_t"] for r in sub}):
                pts = sorted((r["n_b"], r[key], r["n_s"]) for r in sub if r["n_t"] == nt)
                ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=f"n_t={nt}")
            best = pareto_front([(r["n_b"], r[key]) for r in sub])
            ax.plot(*zip(*best), "k--", lw=1, alpha=0.6, label="Pareto front")
            ax.set_xscale("log", base=2)
            ax.set_xlabel("block size n_b = n_s * n_t (matching cost per token)")
            ax.set_ylabel(("query" if key == "quality_q" else "key") + " merge quality (p10 cosine)")
            ax.set_title(f"{scene} ({sub[0]['frames']} frames)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def pareto_front(points):
    """Points not beaten by any cheaper-or-equal point with higher quality, sorted by cost."""
    front, best = [], -np.inf
    for cost, q in sorted(points, key=lambda t: (t[0], -t[1])):
        if q > best:
            front.append((cost, q))
            best = q
    return front


if __name__ == "__main__":
    main()
