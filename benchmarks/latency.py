"""Whole-model latency vs number of frames: dense / fastvggt / httm (the shape of the paper's Table 4).

The command line of `httm_jax.run.bench.benchmark` (what `httm-vggt bench` runs too), with the knobs the CLI
leaves at their defaults; without --out the JSON goes to benchmarks/results/latency.json.

CPU (minutes):   python3 benchmarks/latency.py --frames 2 4 8 --height 112 --width 154
GPU (one H100):  bash benchmarks/gpu_check.sh OUT_DIR   (100 / 300 / 1000 frames at 518x392, bf16, and more)
"""

from __future__ import annotations

import argparse
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout without installing
    sys.path.insert(0, str(ROOT))

from httm_jax.ops.config import MERGE_NAMES  # noqa: E402
from httm_jax.run.bench import benchmark  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--methods", nargs="+", default=list(MERGE_NAMES), choices=MERGE_NAMES)
    ap.add_argument("--height", type=int, default=112, help="multiple of 14")
    ap.add_argument("--width", type=int, default=154, help="multiple of 14")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--repeats", type=int, default=2, help="timed runs after the compiling one")
    ap.add_argument("--frames-chunk", type=int, default=8)
    ap.add_argument("--q", type=float, default=0.2, help="HTTM: kept fraction of the query rows (the paper: 0.2)")
    ap.add_argument("--kv", type=float, default=0.3, help="HTTM: kept fraction of the keys (the paper: 0.3)")
    ap.add_argument("--spatial-block", type=int, default=128)
    ap.add_argument("--temporal-block", type=int, default=30)
    ap.add_argument("--fastvggt-ratio", type=float, default=0.9)
    ap.add_argument("--estimate-dense-above", type=int, default=None,
                    help="above this many frames, dense = rest of model + depth x one timed dense global attention")
    ap.add_argument("--scale-depth", type=int, default=None, help="fewer aggregator layers (CPU smoke runs)")
    ap.add_argument("--config", default=None, help="architecture JSON (reference format; default VGGT-1B)")
    ap.add_argument("--out", default=None, help="JSON file or folder (default: benchmarks/results/latency.json, "
                                                "replaced by a re-run)")
    ap.add_argument("--force", action="store_true", help="replace an existing --out JSON written by bench")
    args = ap.parse_args(argv)
    if args.out is None:
        args.out, args.force = str(RESULTS / "latency.json"), True      # a re-run replaces its own results
    return benchmark(**vars(args))       # bad values: a ValueError naming the setting, before any work


if __name__ == "__main__":
    main()
