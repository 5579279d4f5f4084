"""Simulators: Meta-World (:mod:`examples.envs.metaworld`) and LIBERO (:mod:`examples.envs.libero`).

Each has its task catalogue, a seeded env with the cameras the policy sees, a scripted expert and
a collector that writes a collection (:mod:`examples.datasets.collection`). Importing a package here
imports no simulator; making the first env does.
"""
