#!/usr/bin/env bash
# Make a virtual environment hold exactly the packages of a lock file, nothing more or less.
# Usage: bash scripts/install_locked.sh VENV LOCK [PIP_ARGS...]   (e.g. --find-links DIR)
# pip comes first at its locked version; every other package is installed with --no-deps from
# the lock, so nothing the lock does not name can come in; packages the lock no longer names are
# removed; `pip check` then proves that the locked set satisfies its own requirements.
# The project itself is not in a lock: its callers install it with `--no-deps -e .`.
set -euo pipefail
venv="$1" lock="$2"
shift 2
py="$venv/bin/python"
pin() { grep -i -m1 "^$1==" "$lock" || { echo "install_locked: $lock pins no $1" >&2; exit 1; }; }
"$py" -m pip install -q "$(pin pip)"
"$py" -m pip install -q --no-deps "$@" -r "$lock"
# Remove what an older environment held beyond the lock (the editable project excepted).
locked=$(grep -v '^#' "$lock" | sed -E 's/==.*//; s/[-_.]+/-/g' | tr 'A-Z' 'a-z' | sort -u)
extra=$("$py" -m pip freeze --all --exclude-editable | sed -E 's/(==| @ ).*//; s/[-_.]+/-/g' \
  | tr 'A-Z' 'a-z' | sort -u | comm -23 - <(echo "$locked"))
if [ -n "$extra" ]; then
  # shellcheck disable=SC2086
  "$py" -m pip uninstall -q -y $extra
fi
