"""Meta-World data layer: seeded envs and cameras, expert collection, chunked data sets.

Importing this package imports neither ``mujoco`` nor ``metaworld`` and sets no environment
variable; making the first env does (``MUJOCO_GL`` defaults to ``egl``, see
:mod:`examples.metaworld.env`).
The collection entry point is ``examples.metaworld.collect.collect`` (and ``python -m
examples.metaworld.collect``); it is not re-exported here, so the function never shadows its
module and running the module does not import it twice.
"""

from examples.metaworld.dataset import (
    ChunkDataset,
    InstructionTokenizer,
    Normalizer,
    compute_stats,
    episode_split,
    load_manifest,
    load_stats,
    save_stats,
)
from examples.metaworld.env import (
    DEFAULT_TASKS,
    INSTRUCTIONS,
    TASKS_MT10,
    VIEWS,
    MetaWorldCameras,
    MetaWorldEnv,
    expert_for,
    make_env,
    proprio,
)

__all__ = [
    "DEFAULT_TASKS",
    "INSTRUCTIONS",
    "TASKS_MT10",
    "VIEWS",
    "ChunkDataset",
    "InstructionTokenizer",
    "MetaWorldCameras",
    "MetaWorldEnv",
    "Normalizer",
    "compute_stats",
    "episode_split",
    "expert_for",
    "load_manifest",
    "load_stats",
    "make_env",
    "proprio",
    "save_stats",
]
