"""The cost gap computed in a background process, never blocking the caller."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.dmpc import DmpcController
from groundstation.runtime.gap import GapMonitor, median_gap
from sim.scenario import load_builtin


def test_the_monitor_samples_due_steps_in_the_background_and_skips_while_busy() -> None:
    sc = load_builtin("paper")
    n = sc.initial_state.n
    dmpc = DmpcController(sc.flock, sc.admm, n)
    dmpc.step(sc.initial_state, sc.reference, sc.obstacles)
    plans = np.stack([r.nominal_mps2 for r in dmpc.last_results])
    monitor = GapMonitor(sc.flock, every=5)
    try:
        assert not monitor.offer(3, sc.initial_state, sc.reference, sc.obstacles, plans)  # not due
        assert monitor.offer(5, sc.initial_state, sc.reference, sc.obstacles, plans)
        # The child is still starting (it imports numpy and scipy): the next due step is
        # skipped at once rather than waited for.
        assert not monitor.offer(10, sc.initial_state, sc.reference, sc.obstacles, plans)
        assert monitor.skipped == 1
        gaps = []
        for _ in range(60):  # the child's start-up and one centralized solve
            gaps += monitor.results(wait_s=1.0)
            if gaps:
                break
        assert [g.k for g in gaps] == [5]
        assert math.isfinite(gaps[0].relative) and gaps[0].dmpc_cost > 0.0
        assert median_gap(gaps) == gaps[0].relative
        assert not monitor.errors
    finally:
        monitor.close()


def test_a_sample_that_fails_is_reported_not_raised() -> None:
    sc = load_builtin("paper")
    monitor = GapMonitor(sc.flock, every=1)
    try:
        wrong = np.zeros((3, sc.flock.horizon, sc.flock.dim))  # plans of 3 vehicles, 10 states
        assert monitor.offer(0, sc.initial_state, sc.reference, sc.obstacles, wrong)
        got = []
        for _ in range(60):
            got += monitor.results(wait_s=1.0)
            if monitor.errors:
                break
        assert not got
        assert monitor.errors and "ModelError" in monitor.errors[0]
    finally:
        monitor.close()


def test_a_process_that_cannot_start_ends_the_sampling_not_the_caller(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import subprocess

    sc = load_builtin("paper")
    plans = np.zeros((sc.initial_state.n, sc.flock.horizon, sc.flock.dim))

    def refuse(*args: object, **kwargs: object) -> None:
        raise ValueError("bad value(s) in fds_to_keep")  # as a spawn under some consoles

    monkeypatch.setattr(subprocess, "Popen", refuse)
    monitor = GapMonitor(sc.flock, every=1)
    try:
        assert not monitor.offer(0, sc.initial_state, sc.reference, sc.obstacles, plans)
        assert monitor.errors == [
            "cannot start the gap process: ValueError: bad value(s) in fds_to_keep"
        ]
        assert monitor.results() == []
    finally:
        monitor.close()
