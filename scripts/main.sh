#!/usr/bin/env bash
# The main job on its embedded default (CPU, no downloads): collect Meta-World demonstrations
# with the scripted experts, take the frozen priors this project released (releases/
# metaworld-other40: pre-trained on the 40 Meta-World tasks outside MT10; --frozen-from none
# pre-trains them on the run's own demonstrations instead), train the multi-view VLA policy
# for 2,000 steps (two DDP processes), export it and evaluate it in closed loop on unseen
# layouts. Every stage skips finished work, so a killed job is restarted with the same command.
# Arguments are passed to `python -m examples.pipeline` (see --help).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
.venv/bin/python -m examples.pipeline --frozen-from releases/metaworld-other40 "$@"
