#!/usr/bin/env bash
# Create (or refresh) the project's virtual environment in .venv.
# Idempotent: re-installs only when pyproject.toml or constraints.txt changed.
# Usage: bash scripts/setup.sh [extra,extra,...]   (default extras: dev)
# "docs" is not a pip extra: it installs what the docs build and its browser check need outside
# Python (Debian's Chromium; npm, which fetches the pinned MathJax into .cache/docs/).
set -euo pipefail
cd "$(dirname "$0")/.."
requested="${1:-dev}"
py="${PYTHON:-python3}"
docs=0
extras=""
IFS=, read -ra _names <<<"$requested"
for name in "${_names[@]}"; do
  if [ "$name" = docs ]; then docs=1; elif [ -n "$name" ]; then extras="${extras:+$extras,}$name"; fi
done
apt_install() {  # apt_install PACKAGE...: true when they installed
  command -v apt-get >/dev/null 2>&1 || return 1
  if [ -z "${_apt_updated:-}" ]; then apt-get update -qq >/dev/null || return 1; _apt_updated=1; fi
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
}
if [ "$docs" = 1 ]; then
  if ! command -v chromium >/dev/null 2>&1; then
    echo "setup: installing Chromium for the docs check (apt-get install chromium)" >&2
    if ! apt_install chromium || ! command -v chromium >/dev/null 2>&1; then
      echo "setup: error: could not install Chromium (apt-get install -y chromium);" \
        "the docs check (scripts/docs_check.py) needs it" >&2
      exit 1
    fi
  fi
  if ! command -v npm >/dev/null 2>&1; then
    echo "setup: installing npm for the docs build's MathJax (apt-get install npm)" >&2
    if ! apt_install npm || ! command -v npm >/dev/null 2>&1; then
      echo "setup: error: could not install npm; the docs build installs MathJax with it" >&2
      exit 1
    fi
  fi
fi
# MuJoCo renders offscreen through EGL (Mesa); the machine image normally ships it.
if [[ ",$extras," == *",sim,"* ]] && ! ldconfig -p 2>/dev/null | grep -q "libEGL.so.1"; then
  apt_install libegl1 libgl1-mesa-dri \
    || echo "warning: could not install libegl1/libgl1-mesa-dri; MuJoCo rendering may fail" >&2
fi
if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
fi
stamp=".venv/.installed-$(cat pyproject.toml constraints.txt | sha1sum | cut -c1-12)-${extras//,/_}"
if [ ! -f "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # torch and torchvision first, pinned, so that nothing later swaps them.
  .venv/bin/python -m pip install -q -c constraints.txt torch torchvision
  .venv/bin/python -m pip install -q -c constraints.txt -e ".${extras:+[$extras]}"
  rm -f .venv/.installed-*
  touch "$stamp"
fi
if [ "$docs" = 1 ]; then
  .venv/bin/python scripts/docs_hooks.py  # MathJax for the site, from the npm registry
fi
