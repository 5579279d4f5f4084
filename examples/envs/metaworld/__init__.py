"""Meta-World: its task catalogue, seeded envs and cameras, expert collection.

Importing this package imports neither ``mujoco`` nor ``metaworld`` and sets no environment
variable; making the first env does (``MUJOCO_GL`` defaults to ``egl``, see
:mod:`examples.envs.metaworld.env`).
Its modules: :mod:`.tasks` (the task catalogue, data only), :mod:`.env` (the env and its
cameras, the scripted experts), :mod:`.collect` (``python -m examples.envs.metaworld.collect``)
and :mod:`.perturb` (the perturbation families). Nothing is re-exported here, so importing the
catalogue imports no env code.
"""
