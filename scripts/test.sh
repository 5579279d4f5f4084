#!/usr/bin/env bash
# The test command: lint, the test suite, a strict docs build and its check in a browser.
# Each phase prints its wall time ("[test] setup: 212 s").
set -euo pipefail
cd "$(dirname "$0")/.."
started=$SECONDS
phase() { echo "[test] $1: $((SECONDS - started)) s"; started=$SECONDS; }
# LIBERO's simulator in its own environment (MuJoCo 2.3.7), for tests/examples/test_libero_sim.py,
# installed beside the project's: both mostly wait on downloads.
mkdir -p .cache
bash scripts/setup_libero.sh --sim-only >.cache/setup_libero.log 2>&1 &
libero=$!
# LeRobot's environment (torch < 2.11), for the plugin check after the tests.
bash scripts/setup_lerobot.sh >.cache/setup_lerobot.log 2>&1 &
lerobot=$!
# A failed setup stops the background installs too: their children are listed before they are
# stopped (once they have gone they belong to init). The trap runs under `set -e`, so it must
# never fail itself (nothing is left to stop once an install has ended), and it is cleared when
# the installs are done.
stop() { for pid in "$@"; do { kids=$(pgrep -P "$pid"); kill "$pid"; kill $kids; } 2>/dev/null; done; true; }
trap 'stop "$libero" "$lerobot"' EXIT
bash scripts/setup.sh docs
if ! wait "$libero"; then
  cat .cache/setup_libero.log >&2
  echo "test: error: bash scripts/setup_libero.sh --sim-only failed (its log is above)" >&2
  exit 1
fi
tail -n 1 .cache/setup_libero.log
phase setup
export PYTHONHASHSEED=0 OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
.venv/bin/ruff check .
.venv/bin/ruff format --check .
phase lint
.venv/bin/python -m pytest -n "${PYTEST_WORKERS:-2}" --durations=25 "$@"
phase tests
# The LeRobot plugin against real LeRobot, in its own environment: lerobot-train trains it on a
# data set LeRobot wrote, and it is loaded and acts as lerobot-eval loads it.
if ! wait "$lerobot"; then
  cat .cache/setup_lerobot.log >&2
  echo "test: error: bash scripts/setup_lerobot.sh failed (its log is above)" >&2
  exit 1
fi
trap - EXIT
tail -n 1 .cache/setup_lerobot.log
PYTHONPATH="$PWD" .venv-lerobot/bin/python plugins/lerobot_policy_aml_g3t/check_plugin.py \
  >.cache/check_plugin.log 2>&1 || { cat .cache/check_plugin.log >&2; exit 1; }
tail -n 1 .cache/check_plugin.log
phase lerobot
# Not --quiet: it hides the warnings that --strict turns into a failed build.
NO_MKDOCS_2_WARNING=1 .venv/bin/mkdocs build --strict --site-dir site
echo "docs: built into site/"
# Every page in headless Chromium: console errors, 404s, broken images, unrendered maths,
# anything loaded from off the site; screenshots and report.json in outputs/docs_check/.
.venv/bin/python scripts/docs_check.py --site site --out outputs/docs_check --all
phase docs
