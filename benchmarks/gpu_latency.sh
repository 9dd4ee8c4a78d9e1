#!/usr/bin/env bash
# One prepared GPU run of the latency benchmark (the paper's Table 4 shape): VGGT-1B, random weights,
# 518x392, bf16, 100 / 300 / 1000 frames, dense vs fastvggt vs httm, on one GPU (H100: about 6 minutes).
# Dense above 300 frames is estimated: one dense global-attention call timed at the full length plus the
# measured rest of the model (see benchmarks/latency.py --estimate-dense-above); the JSON rows say so.
#   usage: bash benchmarks/gpu_latency.sh OUT_DIR
set -euo pipefail
out="${1:?usage: bash benchmarks/gpu_latency.sh OUT_DIR}"
mkdir -p "$out"
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=0.92
python3 benchmarks/latency.py --frames 100 300 1000 --height 392 --width 518 --dtype bfloat16 \
  --repeats 1 --estimate-dense-above 300 --out "$out/latency_gpu.json" 2>&1 | tee "$out/latency_gpu.log"
