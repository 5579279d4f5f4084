"""Executing action chunks while the next one is inferred (real-time chunking).

A chunk policy predicts ``H`` actions and executes ``s`` of them (``n_action_steps``) before it
looks again. When inference takes ``d`` control steps, a robot either waits (``"sync"``) or
keeps executing the current chunk while the next one is inferred, and switches when it arrives.
:class:`ChunkExecutor` runs that schedule for any chunk predictor and one of five strategies:

* ``"sync"``: the robot holds still for ``d`` steps after each observation, then executes the
  new chunk from its first action (each cycle lasts ``s + d`` steps);
* ``"naive"``: the next chunk is requested when ``s`` actions of the current one have run; the
  ``d`` actions after them execute during inference, and the new chunk takes over from its
  position ``d`` (the positions aligned with the steps already executed are dropped);
* ``"ensemble"``: as naive, with the overlapping actions of the two chunks averaged with ACT's
  temporal-ensembling weights ``exp(-m i)`` (``i`` 0 for the older prediction);
* ``"guided"``: as naive, the new chunk sampled to continue the old one's unexecuted actions
  with training-free guidance (:func:`aml.sampling.guided_euler_sample`);
* ``"conditioned"``: as naive, the old chunk's ``d`` frozen actions given to the network clean
  (:func:`aml.sampling.prefix_euler_sample`; a head trained with ``realtime_max_delay >= d``).

With ``d = 0`` sync, naive and conditioned are the plain chunk policy. The first chunk of an
episode has nothing to overlap: every strategy waits ``d`` steps for it. Chunks stay in the
predictor's (normalised) action space; a step where the robot waits returns ``None``.

``threaded=True`` runs each request in a worker thread, so that a real robot loop keeps
executing while the chunk is inferred; the switch waits for it after ``d`` steps. Without it
(simulation) the chunk is computed at request time and held back for ``d`` steps: the same
actions, deterministically.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from torch import Tensor

__all__ = ["STRATEGIES", "ChunkExecutor"]

STRATEGIES = ("sync", "naive", "ensemble", "guided", "conditioned")

#: ``predict(batch, prefix, delay, realtime) -> [B, H, D]``; ``prefix`` None for a plain chunk
Predict = Callable[[Any, Tensor | None, int, str], Tensor]


class ChunkExecutor:
    """The action schedule of a chunk policy whose inference takes ``delay`` control steps.

    Args:
        predict: the chunk predictor (``realtime`` is ``"guided"`` or ``"conditioned"`` with a
            prefix, ``"auto"`` without one).
        horizon: ``H``, actions per chunk.
        execute: ``s``, actions executed per chunk (the request comes after ``s``).
        delay: ``d``, control steps an inference takes; ``d <= s`` (one inference at a time)
            and ``s + d <= H`` (the old chunk must cover the steps of the inference).
        strategy: one of :data:`STRATEGIES`.
        ensemble_decay: ACT's ``m`` (0.01) for ``"ensemble"``.
        threaded: infer in a worker thread (a robot loop); ``False``: at request time.

    Attributes:
        switches: the step indices (0-based, since :meth:`reset`) at which a new chunk's first
            action was executed, after the episode's first chunk: the chunk boundaries.
    """

    def __init__(
        self,
        predict: Predict,
        *,
        horizon: int,
        execute: int,
        delay: int = 0,
        strategy: str = "naive",
        ensemble_decay: float = 0.01,
        threaded: bool = False,
    ) -> None:
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}; got {strategy!r}")
        if not 1 <= execute <= horizon:
            raise ValueError(f"execute must be in [1, horizon {horizon}]; got {execute}")
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise ValueError(f"delay must be an integer >= 0; got {delay!r}")
        if strategy != "sync" and execute + delay > horizon:
            raise ValueError(
                f"delay {delay} + execute {execute} exceeds the horizon {horizon}: the current "
                "chunk runs out before the next one arrives"
            )
        if strategy != "sync" and delay > execute:
            raise ValueError(
                f"delay {delay} exceeds execute {execute}: the next request would come before "
                "the last chunk arrived (one inference at a time)"
            )
        if not (math.isfinite(ensemble_decay) and ensemble_decay >= 0):
            raise ValueError(f"ensemble_decay must be finite and >= 0; got {ensemble_decay}")
        self.predict, self.horizon, self.execute, self.delay = predict, horizon, execute, delay
        self.strategy, self.ensemble_decay = strategy, ensemble_decay
        self._pool = ThreadPoolExecutor(max_workers=1) if threaded else None
        self.reset()

    def reset(self) -> None:
        """Forget the current chunk (call at every episode start)."""
        self._chunk: Tensor | None = None
        self._pos = 0
        self._pending: Future | Tensor | None = None
        self._wait = 0  # steps until the pending chunk takes over
        self._hold = 0  # steps the robot still waits
        self._start = 0  # where the pending chunk starts executing
        self._hold_after = 0  # steps the robot waits once the pending chunk takes over
        self._t = 0
        self.switches: list[int] = []

    def _switch_due(self) -> bool:
        return self._pending is not None and self._wait == 0

    @property
    def needs_observation(self) -> bool:
        """True when the next :meth:`step` requests a chunk (and reads its batch)."""
        if self._chunk is None and self._pending is None:
            return True
        due = self._switch_due()
        pos = self._start if due else self._pos
        return (due or self._pending is None) and pos == self.execute

    def step(self, batch: Any) -> Tensor | None:
        """The action ``[B, D]`` to execute now, or ``None`` while the robot waits."""
        if self._switch_due():
            self._switch()
        if self._chunk is None or (self._pending is None and self._pos == self.execute):
            if batch is None:
                raise ValueError("a new chunk is due: step needs an observation batch")
            self._request(batch)
            if self._switch_due():  # no latency to act through: the robot waits, or d = 0
                self._switch()
        if self._hold:
            self._hold -= 1
            self._t += 1
            return None
        action = self._chunk[:, self._pos]
        self._pos += 1
        self._t += 1
        if self._pending is not None:
            self._wait -= 1
        return action

    def close(self) -> None:
        """Stop the worker thread (``threaded`` only)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)

    # ------------------------------------------------------------------ internals

    def _submit(self, batch: Any, prefix: Tensor | None, delay: int, mode: str) -> Any:
        if self._pool is None:
            return self.predict(batch, prefix, delay, mode)
        return self._pool.submit(self.predict, batch, prefix, delay, mode)

    def _request(self, batch: Any) -> None:
        first = self._chunk is None
        d = self.delay
        if first or self.strategy == "sync":
            # nothing to execute meanwhile: the robot waits d steps, then starts at position 0
            self._pending, self._wait, self._start = self._submit(batch, None, 0, "auto"), 0, 0
            self._hold_after = d
            return
        prefix, mode = None, "auto"
        if self.strategy in ("guided", "conditioned"):
            prefix, mode = self._chunk[:, self.execute :], self.strategy
        self._pending = self._submit(batch, prefix, d if prefix is not None else 0, mode)
        self._wait, self._start, self._hold_after = d, d, 0

    def _switch(self) -> None:
        new = self._pending
        new = new.result() if isinstance(new, Future) else new
        if self.strategy == "ensemble" and self._chunk is not None:
            new = self._ensemble(self._chunk, new)
        if self._chunk is not None:
            self.switches.append(self._t + self._hold_after)
        self._chunk, self._pos, self._pending = new, self._start, None
        self._hold = self._hold_after

    def _ensemble(self, old: Tensor, new: Tensor) -> Tensor:
        """``new`` with the positions that ``old`` also covers averaged with it (ACT's
        weights: 1 for the older prediction, ``exp(-m)`` for the newer)."""
        overlap = self.horizon - self.execute  # new[j] and old[execute + j], j < overlap
        w_new = math.exp(-self.ensemble_decay)
        out = new.clone()
        out[:, :overlap] = (old[:, self.execute :] + w_new * new[:, :overlap]) / (1.0 + w_new)
        return out
