"""The env protocol both simulators follow: one task, reset to a numbered state, stepped.

:class:`SimEnv` is what collectors, experts and evaluators rely on, whatever the simulator:

* ``reset(state)`` starts an episode from state ``state`` (Meta-World: a layout seed; LIBERO:
  a benchmark init state, or a fresh placement through ``reset_placement``) and returns the
  observation;
* ``step(action)`` applies one action and returns a :class:`Step`: the observation, whether the
  task succeeded, whether the simulator ended the episode itself, the reward and the
  simulator's info;
* ``close()`` frees the simulator; ``task`` and ``max_steps`` name the task and its step limit.

Observations stay simulator-specific (Meta-World's 39-d state, LIBERO's observation dict); each
simulator's ``proprio`` reads the robot state a policy may see from them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["SimEnv", "Step"]


@dataclass(frozen=True)
class Step:
    """What one action did: ``obs`` after it, ``success`` of the task, ``done`` when the
    simulator ended the episode itself (its step limit), ``reward`` and ``info``."""

    obs: Any
    success: bool
    done: bool = False
    reward: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class SimEnv(Protocol):
    """One task of a simulator (:class:`examples.envs.metaworld.env.MetaWorldEnv`,
    :class:`examples.envs.libero.env.LiberoEnv`)."""

    task: Any
    max_steps: int

    def reset(self, state: int) -> Any: ...

    def step(self, action: np.ndarray) -> Step: ...

    def close(self) -> None: ...
