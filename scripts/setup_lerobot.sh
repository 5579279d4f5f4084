#!/usr/bin/env bash
# Create (or refresh) the LeRobot environment in .venv-lerobot (or $LEROBOT_VENV): exactly
# requirements/lerobot.txt (LeRobot 0.4.4, which pins torch < 2.11 and so cannot share .venv),
# then the project and its LeRobot plugin (plugins/lerobot_policy_aml_g3t), editable, no deps.
# Used by the test command's plugin check; refresh the lock with `bash scripts/lock.sh`.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${LEROBOT_VENV:-.venv-lerobot}"
py="${PYTHON:-python3}"
lock=requirements/lerobot.txt
plugin=plugins/lerobot_policy_aml_g3t
key="$(cat pyproject.toml "$plugin/pyproject.toml" "$lock" scripts/install_locked.sh "$0" | sha1sum | cut -c1-12)"
stamp="$venv/.installed-$key"
if [ -f "$stamp" ]; then exit 0; fi
[ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
bash scripts/install_locked.sh "$venv" "$lock"
"$venv/bin/python" -m pip install -q --no-deps --no-build-isolation -e . -e "$plugin"
"$venv/bin/python" -m pip check
rm -f "$venv"/.installed-*
touch "$stamp"
echo "setup_lerobot: done in $SECONDS s"
