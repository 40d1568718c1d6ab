#!/usr/bin/env bash
# Every GPU figure in one call (a few minutes on one GPU): all timing benchmarks on
# --device cuda plus a short paper-preset pixel run, written to one JSON.
#
#   benchmarks/gpu_check.sh [OUT.json] [more gpu_check.py options, e.g. --compile]
#
# Default OUT: bench-results/gpu_check.json. PYTHON picks the interpreter (default: python).
# The same script's CPU dry path: python benchmarks/gpu_check.py --device cpu --tiny --json X
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-bench-results/gpu_check.json}"
shift || true
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec "${PYTHON:-python}" benchmarks/gpu_check.py --device cuda --json "$out" \
    --log "${out%.json}.log" "$@"
