#!/usr/bin/env bash
# The prepared GPU check (examples/gpu_check.py) under a time limit; exit 2 without a CUDA device.
# Usage: scripts/gpu_check.sh [OUT_DIR] [SECONDS]
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-outputs/gpu_check}"
limit="${2:-300}"
python="${PYTHON:-.venv/bin/python}"
[ -x "$python" ] || python=python
exec timeout "$limit" "$python" -m examples.gpu_check --out "$out"
