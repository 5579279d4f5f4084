"""Meta-World: its task catalogue, seeded envs and cameras, expert collection.

Importing this package imports neither ``mujoco`` nor ``metaworld`` and sets no environment
variable; making the first env does (``MUJOCO_GL`` defaults to ``egl``, see
:mod:`examples.envs.metaworld.env`).
The collection entry point is ``examples.envs.metaworld.collect.collect`` (and ``python -m
examples.envs.metaworld.collect``); it is not re-exported here, so the function never shadows its
module and running the module does not import it twice.
"""

from examples.envs.metaworld.env import (
    MetaWorldCameras,
    MetaWorldEnv,
    expert_for,
    make_env,
    proprio,
)
from examples.envs.metaworld.tasks import DEFAULT_TASKS, INSTRUCTIONS, TASKS_MT10, VIEWS

__all__ = [
    "DEFAULT_TASKS",
    "INSTRUCTIONS",
    "TASKS_MT10",
    "VIEWS",
    "MetaWorldCameras",
    "MetaWorldEnv",
    "expert_for",
    "make_env",
    "proprio",
]
