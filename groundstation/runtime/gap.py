"""The cost gap to centralized MPC, computed in a background process at a lower rate.

:class:`GapMonitor` takes one sample every ``every`` control steps (and only when the
previous one is done) and solves Problem 1 for it in a child process
(:class:`~groundstation.control.gap.CentralizedGap`): a centralized solve of a flock
costs tens of milliseconds and holds its interpreter's lock, so it runs on its own
interpreter, off the control path, at the lowest priority. ``offer`` never blocks;
results are collected with ``results`` whenever the caller likes (the log and the
dashboard).
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Sequence
from multiprocessing.connection import Connection
from pathlib import Path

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


def _evaluate(
    flock: FlockParams,
    k: int,
    position_m: FloatArray,
    velocity_mps: FloatArray,
    reference: Reference,
    obstacles: tuple[Obstacle, ...],
    inputs: FloatArray,
    solvers: dict[tuple[FlockParams, int], CentralizedGap],
) -> CostGap:
    state = FlockState(position_m, velocity_mps)
    key = (flock, state.n)
    if key not in solvers:  # built once per flock size, warm across samples
        solvers.clear()
        solvers[key] = CentralizedGap(flock, state.n)
    return solvers[key].evaluate(k, state, reference, obstacles, inputs)


class GapMonitor:
    """Cost gaps of DMPC's plans to centralized MPC, one sample every ``every`` steps.

    The child is ``python -m groundstation.runtime.gap FD`` on a socket pair, as the
    controller processes are (no ``multiprocessing`` start-up, which needs console file
    descriptors that a terminal dashboard has taken over). It runs at the lowest
    priority on every CPU (the station pins itself to one).

    Args:
        flock: The controller's model, limits and radii.
        every: Sample one step in this many (>= 1).
    """

    def __init__(self, flock: FlockParams, every: int = 10) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.flock = flock
        self.every = every
        self._got = threading.Condition()  # guards what offer, the reader and results share
        self._busy = False
        self._done: list[CostGap] = []
        self.skipped = 0
        """Samples not taken because the previous one was still being solved."""
        self.errors: list[str] = []
        """Why samples failed (a gap that cannot be computed is reported, not raised)."""
        self._conn: Connection | None = None
        self._process: subprocess.Popen[bytes] | None = None
        try:
            ours, theirs = socket.socketpair()
            env = dict(os.environ)
            root = str(Path(__file__).resolve().parents[2])  # where groundstation/ is
            env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
            with theirs:
                self._process = subprocess.Popen(
                    [sys.executable, "-m", "groundstation.runtime.gap", str(theirs.fileno())],
                    pass_fds=(theirs.fileno(),),
                    stdin=subprocess.DEVNULL,
                    env=env,
                )
            self._conn = Connection(ours.detach())
        except (OSError, ValueError, subprocess.SubprocessError) as e:
            self.errors.append(f"cannot start the gap process: {type(e).__name__}: {e}")
            return
        self._reader = threading.Thread(target=self._read, name="cost-gap", daemon=True)
        self._reader.start()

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
        with self._got:
            if self._conn is None:
                return False
            if self._busy:
                self.skipped += 1
                return False
            request = (
                self.flock,
                k,
                np.array(state.position_m),
                np.array(state.velocity_mps),
                reference,
                tuple(obstacles),
                np.array(inputs, dtype=float),
            )
            try:
                self._conn.send(request)
            except (OSError, ValueError) as e:
                self.errors.append(f"the gap process is gone: {e}")
                self._conn = None
                return False
            self._busy = True
        return True

    def _read(self) -> None:
        conn = self._conn
        assert conn is not None
        while True:
            try:
                answer = conn.recv()
            except (EOFError, OSError):
                with self._got:
                    if self._conn is not None:
                        self.errors.append("the gap process ended")
                    self._conn = None
                    self._busy = False
                    self._got.notify_all()
                return
            with self._got:
                self._busy = False
                if isinstance(answer, CostGap):
                    self._done.append(answer)
                else:
                    self.errors.append(str(answer))
                self._got.notify_all()

    def results(self, *, wait_s: float = 0.0) -> list[CostGap]:
        """The gaps computed since the last call (waiting up to ``wait_s`` for one in
        progress)."""
        with self._got:
            if self._busy and wait_s > 0.0:
                self._got.wait_for(lambda: not self._busy, timeout=wait_s)
            out, self._done = self._done, []
        return out

    def close(self) -> None:
        """End the child process (a sample in progress is abandoned)."""
        with self._got:
            conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.close()
        if self._process is not None:
            self._process.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._process.wait(5.0)


def _serve(conn: Connection) -> None:
    """The child: answer each request with a :class:`CostGap` or an error text."""
    with contextlib.suppress(OSError):
        os.nice(19)  # the station's controllers come first
    if hasattr(os, "sched_setaffinity"):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, range(os.cpu_count() or 1))
    solvers: dict[tuple[FlockParams, int], CentralizedGap] = {}
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        try:
            flock, k, position_m, velocity_mps, reference, obstacles, inputs = request
            answer: object = _evaluate(
                flock, k, position_m, velocity_mps, reference, obstacles, inputs, solvers
            )
        except Exception as e:  # reported to the parent, which keeps flying
            answer = f"{type(e).__name__}: {e}"
        try:
            conn.send(answer)
        except (OSError, ValueError):
            return


def median_gap(gaps: Sequence[CostGap]) -> float:
    """The median relative gap of ``gaps`` (nan if none is finite)."""
    values = [g.relative for g in gaps if math.isfinite(g.relative)]
    return float(np.median(values)) if values else math.nan


def main(argv: list[str] | None = None) -> None:
    """``python -m groundstation.runtime.gap FD``: serve the socket at file descriptor FD."""
    args = sys.argv[1:] if argv is None else argv
    conn = Connection(int(args[0]))
    try:
        _serve(conn)
    finally:
        conn.close()


__all__ = ["TOPIC_COST_GAP", "GapMonitor", "cost_gap_payload", "median_gap"]


if __name__ == "__main__":
    main()
