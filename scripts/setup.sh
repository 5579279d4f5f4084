#!/usr/bin/env bash
# Create (or refresh) the project's virtual environment in .venv, exactly as locked.
# Idempotent: re-installs only when pyproject.toml or the lock changed.
# Usage: bash scripts/setup.sh [docs]
# .venv holds exactly requirements/main.txt (every package pinned: the project with all its
# extras; refresh it with `bash scripts/lock.sh`), then this project, editable, with no deps.
# "docs" also installs what the docs build and its browser check need outside Python (Debian's
# Chromium; npm, which fetches the pinned MathJax into .cache/docs/).
set -euo pipefail
cd "$(dirname "$0")/.."
py="${PYTHON:-python3}"
lock=requirements/main.txt
docs=0
case "${1:-}" in
  "") ;;
  docs) docs=1 ;;
  *) echo "setup: error: unknown argument ${1@Q}; usage: bash scripts/setup.sh [docs]" >&2; exit 2 ;;
esac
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
if ! ldconfig -p 2>/dev/null | grep -q "libEGL.so.1"; then
  apt_install libegl1 libgl1-mesa-dri \
    || echo "warning: could not install libegl1/libgl1-mesa-dri; MuJoCo rendering may fail" >&2
fi
if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
fi
stamp=".venv/.installed-$(cat pyproject.toml "$lock" scripts/install_locked.sh | sha1sum | cut -c1-12)"
if [ ! -f "$stamp" ]; then
  bash scripts/install_locked.sh .venv "$lock"
  .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
  .venv/bin/python -m pip check
  rm -f .venv/.installed-*
  touch "$stamp"
fi
if [ "$docs" = 1 ]; then
  .venv/bin/python scripts/docs_hooks.py  # MathJax for the site, from the npm registry
fi
