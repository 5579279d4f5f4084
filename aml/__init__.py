"""AML: Action Manifold Learning.

A DiT action expert that predicts clean action chunks, trained with the velocity-consistent
(reweighted) loss and sampled with a few Euler steps; v- and eps-prediction are baselines
under the same head. Time convention: ``t = 0`` is noise, ``t = 1`` is data.
"""

from aml.dit import DiT, DiTBlock, TimestepEmbedding
from aml.flow import (
    BetaTime,
    LogitNormalTime,
    TimeSampler,
    UniformTime,
    flow_matching_loss,
    from_reversed_denoiser,
    from_reversed_time,
    interpolate,
    reversed_velocity,
    to_action,
    to_noise,
    to_reversed_time,
    to_velocity,
    velocity_consistent_loss,
)
from aml.head import PRESETS, AMLHead, AMLOutput
from aml.sampling import euler_sample, heun_sample

__all__ = [
    "PRESETS",
    "AMLHead",
    "AMLOutput",
    "BetaTime",
    "DiT",
    "DiTBlock",
    "LogitNormalTime",
    "TimeSampler",
    "TimestepEmbedding",
    "UniformTime",
    "euler_sample",
    "flow_matching_loss",
    "from_reversed_denoiser",
    "from_reversed_time",
    "heun_sample",
    "interpolate",
    "reversed_velocity",
    "to_action",
    "to_noise",
    "to_reversed_time",
    "to_velocity",
    "velocity_consistent_loss",
]
