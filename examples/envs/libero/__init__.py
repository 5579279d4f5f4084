"""LIBERO data layer: tasks and init states, privileged geometry, a generic scripted expert.

Importing this package imports neither ``libero`` nor ``mujoco``; making the first env does
(see :mod:`examples.envs.libero.env`). LIBERO needs its own environment (``.venv-libero``): its
MuJoCo 2.3.7 pin conflicts with Meta-World's 3.x.
"""
