#!/usr/bin/env bash
# The test command: lint, the test suite, and a strict docs build.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev,hf,scenes,kinematics,sim
export PYTHONHASHSEED=0 OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/python -m pytest -n "${PYTEST_WORKERS:-2}" "$@"
.venv/bin/mkdocs build --strict --quiet --site-dir site
echo "docs: built into site/"
