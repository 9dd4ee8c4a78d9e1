"""Whole-model latency vs number of frames: dense / fastvggt / httm (the shape of the paper's Table 4).

A thin script over `httm_jax.run.bench` (what `httm-vggt bench` runs): the same options; without --out the JSON
goes to benchmarks/results/latency.json.

CPU (minutes):   python3 benchmarks/latency.py --frames 2 4 8 --height 112 --width 154
GPU (one H100):  bash benchmarks/gpu_check.sh OUT_DIR   (100 / 300 / 1000 frames at 518x392, bf16, and more)
"""

from __future__ import annotations

import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout without installing
    sys.path.insert(0, str(ROOT))

from httm_jax.run.bench import (METHODS, aggregator_flops, global_attention_call, keep_fractions,  # noqa: E402,F401
                            merge_of, run)
from httm_jax.run import bench as _bench  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--out" not in argv and not any(a.startswith("--out=") for a in argv):
        argv += ["--out", str(RESULTS / "latency.json"), "--force"]     # a re-run replaces its own results
    return _bench.main(argv)


if __name__ == "__main__":
    main()
