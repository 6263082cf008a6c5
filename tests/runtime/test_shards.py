"""Controller workers in child processes: a child that dies or never starts costs only
its own vehicles."""

from __future__ import annotations

import dataclasses
import os
import threading
import time

import numpy as np
import pytest

from groundstation.control.admm import LocalController
from groundstation.runtime.shards import controller_processes
from groundstation.runtime.threaded import FlockStepResult, ThreadedDmpc
from sim.scenario import load_builtin
from tests.runtime.conftest import controllers_as


@pytest.fixture
def paper():
    return load_builtin("paper")


def _states(scenario):
    x = scenario.initial_state.stacked()
    return {i: x[i] for i in range(scenario.initial_state.n)}


def test_the_workers_are_spread_over_the_processes(paper) -> None:
    n = paper.initial_state.n
    dmpc = ThreadedDmpc(paper.flock, paper.admm, n, processes=2)
    try:
        res = dmpc.step(_states(paper), paper.reference, paper.obstacles, time.monotonic() + 10.0)
        assert set(res.inputs) == set(range(n)) and not res.errors
        pids = dmpc.process_ids
        assert set(pids) == set(range(1, n, 2))  # vehicle i in process i mod 2
        assert len(set(pids.values())) == 1 and os.getpid() not in pids.values()
        assert dmpc.fallback_reason is None
    finally:
        dmpc.close()


def test_a_controller_process_that_dies_mid_step_fails_its_vehicles_only(paper) -> None:
    n = paper.initial_state.n
    # Never converges: the step iterates until the deadline is near, so the kill below
    # lands in the middle of it.
    admm = dataclasses.replace(paper.admm, epsilon=1e-12, max_iterations=10_000)
    dmpc = ThreadedDmpc(paper.flock, admm, n, processes=2)
    try:
        states = _states(paper)
        warm = dmpc.step(states, paper.reference, paper.obstacles, time.monotonic() + 10.0)
        assert not warm.errors and not warm.late
        child = set(dmpc.process_ids)
        got: list[FlockStepResult] = []
        start = time.monotonic()
        deadline = start + 2.0
        runner = threading.Thread(
            target=lambda: got.append(dmpc.step(states, paper.reference, paper.obstacles, deadline))
        )
        runner.start()
        time.sleep(0.3)
        dmpc.kill_process_of(min(child))
        runner.join(5.0)
        assert got, "the step did not return"
        res = got[0]
        assert time.monotonic() - start < 2.0 + 0.2
        assert set(res.errors) == child
        assert all("controller process" in e for e in res.errors.values())
        ours = set(range(n)) - child
        assert set(res.inputs) == ours and not set(res.late) & ours
        assert all(
            np.linalg.norm(u) <= paper.flock.max_accel_mps2 + 1e-9 for u in res.inputs.values()
        )
        # Later steps fail those vehicles at once and nobody waits for them.
        t0 = time.monotonic()
        later = dmpc.step(states, paper.reference, paper.obstacles, time.monotonic() + 0.5)
        assert set(later.errors) == child and set(later.inputs) == ours and not later.late
        assert time.monotonic() - t0 < 0.5
    finally:
        dmpc.close()


def test_a_controller_process_that_does_not_start_in_time_is_replaced_by_threads(paper) -> None:
    n = paper.initial_state.n
    dmpc = ThreadedDmpc(paper.flock, paper.admm, n, processes=2, start_timeout_s=0.0)
    try:
        res = dmpc.step(_states(paper), paper.reference, paper.obstacles, time.monotonic() + 10.0)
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
