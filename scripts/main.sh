#!/usr/bin/env bash
# The main job on its embedded default (CPU, no downloads).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev,sim
.venv/bin/python -m examples.benchmarks.manifold "$@"
