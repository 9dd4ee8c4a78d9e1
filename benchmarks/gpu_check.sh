#!/usr/bin/env bash
# The one prepared GPU run (environment, correctness on the GPU, latency table, layer split, PyTorch side by
# side) within --budget-s of wall clock (default 480). JSON and log in OUT_DIR; see benchmarks/gpu_check/.
#   usage: bash benchmarks/gpu_check.sh OUT_DIR [--budget-s 480] [--smoke] [--refs DIR (default $HTTM_REFS)]
set -euo pipefail
out="${1:?usage: bash benchmarks/gpu_check.sh OUT_DIR [--budget-s 480] [--smoke] [--refs DIR]}"
shift
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
exec python3 -m benchmarks.gpu_check "$out" "$@"
