"""Output fidelity of merged VGGT against dense VGGT on real frames.

For each scene (kitchen: 25 continuous frames, llff_fern: 20, room: 8 sparse low-overlap views) and each
model (the tiny reference weights of tests/fixtures; random weights of the VGGT-1B architecture at reduced
resolution), run dense, httm (q 0.2 / kv 0.3 remaining), httm without outlier filtering at the same query
length (the paper's ablation: q 0.8 merged, 0 outliers) and fastvggt (its default, ~0.34 remaining), and
report the relative error ||y - y_dense|| / ||y_dense|| of every output: aggregator tokens (every layer the
heads read), depth, world points and pose encodings, plus HTTM's merge quality per global layer.

    python3 benchmarks/fidelity.py                 # both models, all scenes (minutes on 2 CPU cores)
    python3 benchmarks/fidelity.py --models tiny --frames 8
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

try:
    from benchmarks._common import FRAMES, ROOT, machine, print_table, setup_jax, write_result
except ImportError:  # run as a script: benchmarks/ is sys.path[0]
    from _common import FRAMES, ROOT, machine, print_table, setup_jax, write_result

SCENES = {"kitchen": 25, "llff_fern": 20, "room": 8}
TINY = ROOT / "tests" / "fixtures" / "tiny"


def methods():
    from httm_jax import FastVGGTConfig, HTTMConfig

    return {
        "dense": None,
        "httm": HTTMConfig.from_keep(0.2, 0.3),
        "httm_no_outliers": HTTMConfig.from_keep(0.2, 0.3, q_outlier_ratio=0.0),
        "fastvggt": FastVGGTConfig(),
    }


def load_model(name: str, args):
    """(base VGGTConfig without merging, params, width) of a named model."""
    from safetensors.numpy import load_file

    from httm_jax.models.vggt import VGGTConfig, random_params
    from httm_jax.weights.config import read_config
    from httm_jax.weights.keys import from_torch_state_dict

    if name == "tiny":
        cfg = read_config(TINY / "config.json", enable_track=False)
        params = from_torch_state_dict(
            {k: v for k, v in load_file(TINY / "weights.safetensors").items() if not k.startswith("track_head")},
            cfg)
        return cfg, params, args.tiny_width
    cfg = VGGTConfig(enable_track=False)
    return cfg, random_params(cfg, seed=0), args.width


def load_frames(scene: str, frames: int, width: int) -> np.ndarray:
    """[S, H, W, 3] in [0, 1]: the bundled 518-wide JPEGs, resized to `width` (multiple of 14) if smaller."""
    from PIL import Image

    from httm_jax.utils.preprocess import list_images

    files = list_images(FRAMES / scene)[:frames]
    out = []
    for f in files:
        im = Image.open(f).convert("RGB")
        w, h = im.size
        nh = max(14, round(h * width / w / 14) * 14)
        out.append(np.asarray(im.resize((width, nh), Image.BICUBIC), np.float32) / 255.0)
    hs = {o.shape[0] for o in out}
    if len(hs) > 1:  # mixed sizes: centre-crop to the smallest height
        m = min(hs)
        out = [o[(o.shape[0] - m) // 2:(o.shape[0] - m) // 2 + m] for o in out]
    return np.stack(out)


def relative_error(y, ref) -> float:
    y, ref = np.asarray(y, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(y - ref) / max(np.linalg.norm(ref), 1e-30))


def run_model(cfg, params, images, merge):
    """Outputs of one config: the model's dict plus the aggregator layers, and per-layer merge stats."""
    import jax

    from httm_jax.models.vggt import VGGT

    c = dataclasses.replace(cfg, merge=merge)
    model = VGGT(c)
    out = jax.jit(lambda p, x: model.apply(p, x, return_aggregator=True, return_stats=True))(params, images)
    return jax.tree_util.tree_map(np.asarray, out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["tiny", "1b-random"], choices=["tiny", "1b-random"])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    ap.add_argument("--frames", type=int, default=None, help="cap the frames per scene")
    ap.add_argument("--tiny-width", type=int, default=518)
    ap.add_argument("--width", type=int, default=224, help="image width for the VGGT-1B model")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    setup_jax("highest")
    rows, per_layer = [], []
    for model_name in args.models:
        cfg, params, width = load_model(model_name, args)
        for scene in args.scenes:
            n = min(SCENES[scene], args.frames or SCENES[scene])
            images = load_frames(scene, n, width)[None]
            outs = {name: run_model(cfg, params, images, m) for name, m in methods().items()}
            ref = outs["dense"]
            for name, out in outs.items():
                if name == "dense":
                    continue
                row = {"model": model_name, "scene": scene, "frames": n, "hw": f"{images.shape[2]}x{images.shape[3]}",
                       "method": name}
                layers = sorted(ref["aggregator"])
                row["tokens_last"] = relative_error(out["aggregator"][layers[-1]], ref["aggregator"][layers[-1]])
                row["tokens_mean"] = float(np.mean([relative_error(out["aggregator"][i], ref["aggregator"][i])
                                                    for i in layers]))
                for key in ("depth", "world_points", "pose_enc", "depth_conf"):
                    row[key] = relative_error(out[key], ref[key])
                stats = out.get("merge_stats") or {}
                q_key = "q_merge_quality" if "q_merge_quality" in stats else "merge_quality"
                k_key = "k_merge_quality" if "k_merge_quality" in stats else "merge_quality"
                if q_key in stats:
                    qq, qk = np.asarray(stats[q_key]).mean(-1), np.asarray(stats[k_key]).mean(-1)  # [layers]
                    row["quality_q"], row["quality_k"] = float(np.nanmean(qq)), float(np.nanmean(qk))
                    for li, a, b in zip(np.asarray(stats["layer"]), qq, qk):
                        per_layer.append({"model": model_name, "scene": scene, "method": name, "layer": int(li),
                                          "quality_q": float(a), "quality_k": float(b)})
                rows.append(row)
                print_table([row], list(row), title="")
    cols = ["model", "scene", "frames", "hw", "method", "tokens_last", "tokens_mean", "depth", "world_points",
            "pose_enc", "quality_q", "quality_k"]
    print_table(rows, cols, title="relative error vs dense (lower is better); merge quality = p10 cosine")
    write_result({"benchmark": "fidelity", "machine": machine(), "args": vars(args), "rows": rows,
                "per_layer": per_layer}, args.out, "fidelity.json")


if __name__ == "__main__":
    main()
