#!/usr/bin/env bash
# The test command: lint, the test suite, a strict docs build and its check in a browser.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev,hf,scenes,kinematics,sim,lerobot,libero,docs
# LIBERO's simulator in its own environment (MuJoCo 2.3.7): tests/examples/test_libero_sim.py
bash scripts/setup_libero.sh --sim-only
export PYTHONHASHSEED=0 OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/python -m pytest -n "${PYTEST_WORKERS:-2}" "$@"
.venv/bin/mkdocs build --strict --quiet --site-dir site
echo "docs: built into site/"
# Every page in headless Chromium: console errors, 404s, broken images, unrendered maths,
# anything loaded from off the site; screenshots and report.json in outputs/docs_check/.
.venv/bin/python scripts/docs_check.py --site site --out outputs/docs_check --all
