"""The cost gap to centralized MPC, computed in a background process at a lower rate.

:class:`GapMonitor` takes one sample every ``every`` control steps (and only when the
previous one is done) and solves Problem 1 for it in a child process
(:class:`~groundstation.control.gap.CentralizedGap`): a centralized solve of a flock
costs tens of milliseconds and holds its interpreter's lock, so it runs on its own
interpreter, off the control path. ``offer`` never blocks; results are collected with
``results`` whenever the caller likes (the log and the dashboard).
"""

from __future__ import annotations

import concurrent.futures
import functools
import math
import multiprocessing
import threading
from collections.abc import Sequence

import numpy as np

from groundstation.control.gap import CentralizedGap, CostGap
from groundstation.control.params import FlockParams
from groundstation.control.types import FloatArray, FlockState, Obstacle, Reference

TOPIC_COST_GAP = "/controller/cost_gap"
"""Log channel of the sampled cost gaps (docs/log-format.md)."""


def cost_gap_payload(gap: CostGap) -> dict[str, float | int | None]:
    """The JSON record of one gap on :data:`TOPIC_COST_GAP` (nan becomes null)."""

    def num(v: float) -> float | None:
        return v if math.isfinite(v) else None

    return {
        "k": gap.k,
        "dmpc_cost": num(gap.dmpc_cost),
        "centralized_cost": num(gap.centralized_cost),
        "relative": num(gap.relative),
        "solve_ms": num(gap.solve_ms),
    }


@functools.lru_cache(maxsize=2)
def _solver(flock: FlockParams, n: int) -> CentralizedGap:
    """The child process's solver for this flock (built once, warm across samples)."""
    return CentralizedGap(flock, n)


def _evaluate(
    flock: FlockParams,
    k: int,
    position_m: FloatArray,
    velocity_mps: FloatArray,
    reference: Reference,
    obstacles: tuple[Obstacle, ...],
    inputs: FloatArray,
) -> CostGap:
    state = FlockState(position_m, velocity_mps)
    return _solver(flock, state.n).evaluate(k, state, reference, obstacles, inputs)


class GapMonitor:
    """Cost gaps of DMPC's plans to centralized MPC, one sample every ``every`` steps.

    Args:
        flock: The controller's model, limits and radii.
        every: Sample one step in this many (>= 1).
    """

    def __init__(self, flock: FlockParams, every: int = 10) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.flock = flock
        self.every = every
        # spawn: the station and simulator run threads, which fork would copy mid-state.
        self._pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn")
        )
        self._lock = threading.Lock()  # offer/results may come from different threads
        self._pending: concurrent.futures.Future[CostGap] | None = None
        self._done: list[CostGap] = []
        self.skipped = 0
        """Samples not taken because the previous one was still being solved."""
        self.errors: list[str] = []
        """Why samples failed (a gap that cannot be computed is reported, not raised)."""

    def offer(
        self,
        k: int,
        state: FlockState,
        reference: Reference,
        obstacles: Sequence[Obstacle],
        inputs: FloatArray,
    ) -> bool:
        """Sample step ``k`` if it is due and the solver is free; never blocks.

        Args:
            k: The step.
            state: The flock's state at k.
            reference: x_r(k).
            obstacles: The obstacles at k.
            inputs: (n, H, m) DMPC's planned inputs of every vehicle at k.

        Returns:
            Whether the sample was taken.
        """
        if k % self.every:
            return False
        with self._lock:
            self._collect()
            if self._pending is not None:
                self.skipped += 1
                return False
            self._pending = self._pool.submit(
                _evaluate,
                self.flock,
                k,
                np.array(state.position_m),
                np.array(state.velocity_mps),
                reference,
                tuple(obstacles),
                np.array(inputs, dtype=float),
            )
        return True

    def _collect(self) -> None:
        pending = self._pending
        if pending is None or not pending.done():
            return
        self._pending = None
        try:
            self._done.append(pending.result())
        except Exception as e:  # reported, never raised into the control loop
            self.errors.append(f"{type(e).__name__}: {e}")

    def results(self, *, wait_s: float = 0.0) -> list[CostGap]:
        """The gaps computed since the last call (waiting up to ``wait_s`` for one in
        progress)."""
        with self._lock:
            pending = self._pending
        if pending is not None and wait_s > 0.0:
            concurrent.futures.wait([pending], timeout=wait_s)
        with self._lock:
            self._collect()
            out, self._done = self._done, []
        return out

    def close(self) -> None:
        """End the child process (a sample in progress is abandoned)."""
        self._pool.shutdown(wait=False, cancel_futures=True)


def median_gap(gaps: Sequence[CostGap]) -> float:
    """The median relative gap of ``gaps`` (nan if none is finite)."""
    values = [g.relative for g in gaps if math.isfinite(g.relative)]
    return float(np.median(values)) if values else math.nan


__all__ = ["TOPIC_COST_GAP", "GapMonitor", "cost_gap_payload", "median_gap"]
