#!/usr/bin/env bash
# Create (or refresh) the project's virtual environment in .venv.
# Idempotent: re-installs only when pyproject.toml or constraints.txt changed.
# Usage: bash scripts/setup.sh [extra,extra,...]   (default extras: dev)
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-dev}"
py="${PYTHON:-python3}"
# MuJoCo renders offscreen through EGL (Mesa); the machine image normally ships it.
if [[ ",$extras," == *",sim,"* ]] && ! ldconfig -p 2>/dev/null | grep -q "libEGL.so.1"; then
  if command -v apt-get >/dev/null 2>&1; then
    (apt-get update -qq && apt-get install -y -qq libegl1 libgl1-mesa-dri) >/dev/null \
      || echo "warning: could not install libegl1/libgl1-mesa-dri; MuJoCo rendering may fail" >&2
  fi
fi
if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
fi
stamp=".venv/.installed-$(cat pyproject.toml constraints.txt | sha1sum | cut -c1-12)-${extras//,/_}"
if [ ! -f "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # torch and torchvision first, pinned, so that nothing later swaps them.
  .venv/bin/python -m pip install -q -c constraints.txt torch torchvision
  .venv/bin/python -m pip install -q -c constraints.txt -e ".[${extras}]"
  rm -f .venv/.installed-*
  touch "$stamp"
fi
