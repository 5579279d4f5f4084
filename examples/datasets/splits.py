"""Train, validation and test splits of the states an episode starts from: one rule for all.

A policy is trained on demonstrations from *train* states, every choice (options, steps,
augmentation, expert settings) is made on *validation* states, and tables report *test* states.

* **Meta-World**: a layout is its seed (:meth:`examples.envs.metaworld.env.MetaWorldEnv.reset`: the
  same seed gives the same layout). Seeds ``[0, 50_000)`` are train, ``[50_000, 100_000)``
  validation, ``[100_000, ...)`` test; episode ``k`` of a split uses seed ``offset + k``.
* **LIBERO**: test is the benchmark's own 50 init states of each task (the standard protocol).
  Train and validation are fresh placements from the environment's own placement sampler,
  seeded per task with seeds ``[0, 50_000)`` and ``[50_000, 100_000)``; no demonstration starts
  from a benchmark init state.

A state is named by a string, ``"layout:<seed>"``, ``"placement:<seed>"`` or ``"init:<index>"``.
A trained policy records the states its demonstrations started from
(:attr:`examples.policies.multiview.configuration.PolicyConfig.trained_states`, per task), and every
evaluation reports ``trained_states_evaluated``: how many of its evaluated states a demonstration
started from (0 for any figure the docs report; None when the policy does not record its states).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

__all__ = [
    "LIBERO_PLACEMENT_OFFSETS",
    "METAWORLD_OFFSETS",
    "SPLITS",
    "TrainedStateError",
    "check_untrained",
    "episode_state",
    "layout_split",
    "trained_states_evaluated",
]

SPLITS = ("train", "validation", "test")
#: the first Meta-World layout seed of each split (test starts at the evaluator's default)
METAWORLD_OFFSETS = {"train": 0, "validation": 50_000, "test": 100_000}
#: the first LIBERO placement seed of the train and validation splits (test: the init states)
LIBERO_PLACEMENT_OFFSETS = {"train": 0, "validation": 50_000}


class TrainedStateError(ValueError):
    """An evaluation would score a policy on states its demonstrations started from."""


def layout_split(seed: int) -> str:
    """The split of a Meta-World layout seed."""
    if seed < 0:
        raise ValueError(f"a layout seed is >= 0; got {seed}")
    if seed >= METAWORLD_OFFSETS["test"]:
        return "test"
    return "validation" if seed >= METAWORLD_OFFSETS["validation"] else "train"


def episode_state(entry: Mapping[str, Any]) -> str:
    """The name of the state a collected episode started from (a manifest entry): its LIBERO
    placement seed, its LIBERO init state, or its Meta-World layout seed."""
    if entry.get("placement_seed") is not None:
        return f"placement:{int(entry['placement_seed'])}"
    if entry.get("init_index") is not None:
        return f"init:{int(entry['init_index'])}"
    if entry.get("layout_seed") is not None:
        return f"layout:{int(entry['layout_seed'])}"
    raise ValueError(f"the episode entry {dict(entry)} names no starting state")


def trained_states_evaluated(
    trained: Mapping[str, Iterable[str]], evaluated: Mapping[str, Iterable[str]]
) -> int | None:
    """How many ``evaluated`` states (per task) are among the ``trained`` ones of that task;
    None when ``trained`` is empty (a policy that does not record its states)."""
    if not trained:
        return None
    return sum(len(set(states) & set(trained.get(task, ()))) for task, states in evaluated.items())


def check_untrained(
    trained: Mapping[str, Iterable[str]],
    evaluated: Mapping[str, Iterable[str]],
    *,
    allow: bool = False,
) -> int | None:
    """:func:`trained_states_evaluated`, refusing a count above 0 unless ``allow``.

    Raises:
        TrainedStateError: naming the first task and states a demonstration started from.
    """
    count = trained_states_evaluated(trained, evaluated)
    if count and not allow:
        task, states = next(
            (t, sorted(set(s) & set(trained.get(t, ())))) for t, s in evaluated.items()
            if set(s) & set(trained.get(t, ()))
        )  # fmt: skip
        raise TrainedStateError(
            f"{count} evaluated state(s) are states the policy's demonstrations started from "
            f"(task {task}: {states[:5]}{' ...' if len(states) > 5 else ''}); evaluate on the "
            "test split (examples.datasets.splits), or pass --allow-trained-states for a figure "
            "that "
            "is reported as measured on training states"
        )
    return count
