"""Controller workers in child processes: a child that dies or never starts costs only
its own vehicles.

Processes need the real clock. The deadlines here are a minute, far beyond what a step
takes, so that no outcome depends on the machine's speed; a test that a step does not
wait for a dead child waits for the step's return for half its deadline.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Mapping

import numpy as np
import pytest

from groundstation.control.admm import LocalController
from groundstation.control.types import FloatArray, Reference
from groundstation.runtime.shards import controller_processes
from groundstation.runtime.threaded import FlockStepResult, ThreadedDmpc
from sim.scenario import load_builtin
from tests.runtime.conftest import controllers_as


@pytest.fixture
def paper():
    return load_builtin("paper")


DEADLINE_S = 60.0
"""Every step's deadline, from its start (s)."""


def _states(scenario):
    x = scenario.initial_state.stacked()
    return {i: x[i] for i in range(scenario.initial_state.n)}


def _telling(reference: Reference, began: threading.Event) -> Reference:
    """``reference``, setting ``began`` when a step reads it (once it has chosen the
    vehicles that take part)."""

    class Telling(Reference):
        def stacked(self) -> FloatArray:
            began.set()
            return super().stacked()

    return Telling(reference.position_m, reference.velocity_mps)


def _step_returning(
    dmpc: ThreadedDmpc,
    states: Mapping[int, FloatArray],
    reference: Reference,
    obstacles,
    began: threading.Event | None = None,
) -> tuple[threading.Thread, list[FlockStepResult]]:
    """A step in its own thread, with DEADLINE_S; its result lands in the list."""
    got: list[FlockStepResult] = []
    runner = threading.Thread(
        target=lambda: got.append(
            dmpc.step(
                states,
                reference if began is None else _telling(reference, began),
                obstacles,
                time.monotonic() + DEADLINE_S,
            )
        ),
        daemon=True,
    )
    runner.start()
    return runner, got


def test_the_workers_are_spread_over_the_processes(paper) -> None:
    n = paper.initial_state.n
    dmpc = ThreadedDmpc(paper.flock, paper.admm, n, processes=2)
    try:
        res = dmpc.step(
            _states(paper), paper.reference, paper.obstacles, time.monotonic() + DEADLINE_S
        )
        assert set(res.inputs) == set(range(n)) and not res.errors
        pids = dmpc.process_ids
        assert set(pids) == set(range(1, n, 2))  # vehicle i in process i mod 2
        assert len(set(pids.values())) == 1 and os.getpid() not in pids.values()
        assert dmpc.fallback_reason is None
    finally:
        dmpc.close()


def test_a_controller_process_that_dies_mid_step_fails_its_vehicles_only(paper) -> None:
    n = paper.initial_state.n
    dmpc = ThreadedDmpc(paper.flock, paper.admm, n, processes=2)
    try:
        states = _states(paper)
        warm = dmpc.step(states, paper.reference, paper.obstacles, time.monotonic() + DEADLINE_S)
        assert not warm.errors and not warm.late
        child = set(dmpc.process_ids)
        # Stopped, the child is alive but answers nothing: the step waits for its
        # vehicles until it dies, which it does once the step has begun.
        os.kill(dmpc.process_ids[min(child)], signal.SIGSTOP)
        began = threading.Event()
        runner, got = _step_returning(dmpc, states, paper.reference, paper.obstacles, began)
        assert began.wait(DEADLINE_S)
        dmpc.kill_process_of(min(child))
        runner.join(DEADLINE_S / 2)
        assert got, "the step waited for the dead child's vehicles"
        res = got[0]
        assert set(res.errors) == child
        assert all("controller process" in e for e in res.errors.values())
        ours = set(range(n)) - child
        assert set(res.inputs) == ours and not set(res.late) & ours
        assert all(
            np.linalg.norm(u) <= paper.flock.max_accel_mps2 + 1e-9 for u in res.inputs.values()
        )
        # Later steps fail those vehicles at once and nobody waits for them.
        runner, got = _step_returning(dmpc, states, paper.reference, paper.obstacles)
        runner.join(DEADLINE_S / 2)
        assert got, "a later step waited for the dead child's vehicles"
        later = got[0]
        assert set(later.errors) == child and set(later.inputs) == ours and not later.late
    finally:
        dmpc.close()


def test_a_controller_process_that_does_not_start_in_time_is_replaced_by_threads(paper) -> None:
    n = paper.initial_state.n
    dmpc = ThreadedDmpc(paper.flock, paper.admm, n, processes=2, start_timeout_s=0.0)
    try:
        res = dmpc.step(
            _states(paper), paper.reference, paper.obstacles, time.monotonic() + DEADLINE_S
        )
        assert dmpc.fallback_reason is not None and "no answer" in dmpc.fallback_reason
        assert set(res.inputs) == set(range(n)) and not res.errors and not res.late
        assert dmpc.process_ids == {}
    finally:
        dmpc.close()


def test_custom_controllers_are_refused_in_processes(paper) -> None:
    with pytest.raises(ValueError, match="default controllers"):
        ThreadedDmpc(
            paper.flock, paper.admm, 10, processes=2, controllers=controllers_as(LocalController)
        )


@pytest.mark.parametrize(
    ("setting", "n", "cpus", "expected"),
    [(0, 10, 2, 2), (0, 10, 8, 8), (0, 3, 8, 3), (0, 10, 1, 1), (1, 10, 8, 1), (4, 2, 8, 2)],
)
def test_the_number_of_controller_processes(setting, n, cpus, expected) -> None:
    assert controller_processes(setting, n, cpus) == expected
