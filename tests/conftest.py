import os

# MuJoCo picks its GL backend when it is first imported; a test that imports metaworld before
# examples.envs.metaworld.env.import_mujoco would otherwise leave the worker on a backend that
# cannot render headless. The suite renders through EGL, as scripts/main.sh does.
os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from hypothesis import settings

torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))

# The one hypothesis profile of the suite: tests do not set their own example counts.
settings.register_profile("ci", max_examples=20, deadline=None, derandomize=True)
settings.register_profile("dev", max_examples=20, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
