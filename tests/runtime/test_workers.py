"""Controller workers in threads: same answers as the single-threaded DMPC, and faults
that stay with their own vehicle.

The threads run in simulated time (:class:`SimulatedClock`): computing takes none, a
deadline passes only when every thread waits for it, so what happens at a deadline does
not depend on the machine's speed. Child processes need the real clock; their deadlines
are long enough never to be reached.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from groundstation.control.admm import LocalController
from groundstation.control.dmpc import DmpcController
from groundstation.control.graph import neighbour_sets
from groundstation.control.problem import uncoordinated_obstacles
from groundstation.control.types import FlockState
from groundstation.runtime.threaded import ThreadedDmpc
from groundstation.runtime.transport import SimulatedClock
from sim.flock import step_flock
from sim.scenario import load_builtin
from tests.runtime.conftest import controllers_as


@pytest.fixture
def paper():
    return load_builtin("paper")


def _run_both(scenario, steps: int, processes: int = 1):
    n = scenario.initial_state.n
    ref = DmpcController(scenario.flock, scenario.admm, n)
    # The workers and the thread calling step wait on the simulated clock.
    clock = SimulatedClock(n + 1) if processes == 1 else time.monotonic
    threaded = ThreadedDmpc(scenario.flock, scenario.admm, n, clock=clock, processes=processes)
    local_stops = 0
    try:
        state = scenario.initial_state
        reference = scenario.reference
        worst = 0.0
        for _ in range(steps):
            out = ref.step(state, reference, scenario.obstacles)
            x = state.stacked()
            res = threaded.step(
                {i: x[i] for i in range(n)},
                reference,
                scenario.obstacles,
                deadline_s=clock() + 60.0,
            )
            assert not res.late and not res.errors
            u = np.vstack([res.inputs[i] for i in range(n)])
            worst = max(worst, float(np.max(np.abs(u - out.input_mps2))))
            assert res.iterations == out.stats.iterations
            # The safety filter's certificate is the same, and so are its counts.
            assert res.separation_bound_m == pytest.approx(out.stats.separation_bound_m, abs=1e-9)
            changed, kept, relaxed = res.filter_counts
            assert (changed + kept, kept, relaxed) == (
                out.stats.filtered,
                out.stats.kept,
                out.stats.relaxed,
            )
            each = [c.iteration for c in ref.controllers]
            assert [res.vehicle_iterations[i] for i in range(n)] == each
            local_stops += len(set(each)) > 1
            state = step_flock(state, out.input_mps2, scenario.flock.sample_time_s)
            reference = reference.at(scenario.flock.sample_time_s)
        if scenario.admm.stop == "local":
            assert local_stops > 0  # some step had vehicles stop before others
        if isinstance(clock, SimulatedClock):
            assert clock.jumps == 0  # no worker ever waited for a deadline
        return worst
    finally:
        threaded.close()


@pytest.mark.parametrize(("stop", "avoid"), [("global", False), ("local", False), ("global", True)])
def test_threaded_workers_apply_the_inputs_of_the_synchronous_controller(
    paper, stop, avoid
) -> None:
    admm = dataclasses.replace(paper.admm, stop=stop, avoid_uncoordinated=avoid)
    scenario = dataclasses.replace(paper, admm=admm)
    if avoid:  # the paper's start, gathering: mates beyond r_c close in on each other
        s = scenario.initial_state
        gathering = -0.15 * (s.position_m - s.position_m.mean(axis=0))
        s = FlockState(s.position_m, gathering)
        scenario = dataclasses.replace(scenario, initial_state=s)
        nbrs = neighbour_sets(s.position_m, scenario.flock.r_comm_m)
        extra = uncoordinated_obstacles(s.position_m, s.velocity_mps, nbrs, scenario.flock)
        assert sum(pos.shape[0] for pos, _ in extra) > 0
    assert _run_both(scenario, steps=12) < 1e-9


@pytest.mark.parametrize("processes", [2, 3])
def test_workers_in_child_processes_apply_the_inputs_of_the_synchronous_controller(
    paper, processes
) -> None:
    # Three processes: messages between the two children go through the station.
    assert _run_both(paper, steps=8, processes=processes) < 1e-9


class _Raising(LocalController):
    def solve(self):  # type: ignore[override]
        raise RuntimeError("solver exploded")


_one_raises = controllers_as(_Raising, [2])


@pytest.mark.parametrize("stop", ["global", "local"])
def test_a_worker_that_raises_is_reported_and_the_others_still_answer(paper, stop) -> None:
    n = paper.initial_state.n
    admm = dataclasses.replace(paper.admm, stop=stop)
    clock = SimulatedClock(n + 1)
    threaded = ThreadedDmpc(paper.flock, admm, n, clock=clock, controllers=_one_raises)
    try:
        x = paper.initial_state.stacked()
        start = clock()
        res = threaded.step(
            {i: x[i] for i in range(n)}, paper.reference, paper.obstacles, deadline_s=start + 2.0
        )
        assert set(res.errors) == {2}
        assert "solver exploded" in res.errors[2]
        assert set(res.inputs) == set(range(n)) - {2}
        assert all(
            np.linalg.norm(u) <= paper.flock.max_accel_mps2 + 1e-9 for u in res.inputs.values()
        )
        # Nobody waited for the worker that raised: no deadline was reached.
        assert clock() == start and clock.jumps == 0
    finally:
        threaded.close()


def test_vehicles_left_out_take_no_part(paper) -> None:
    n = paper.initial_state.n
    clock = SimulatedClock(n + 1)
    threaded = ThreadedDmpc(paper.flock, paper.admm, n, clock=clock)
    try:
        x = paper.initial_state.stacked()
        res = threaded.step(
            {i: x[i] for i in range(n) if i != 4},
            paper.reference,
            paper.obstacles,
            deadline_s=clock() + 60.0,
        )
        assert set(res.inputs) == set(range(n)) - {4}
        assert not res.late
    finally:
        threaded.close()


class _Slow(LocalController):
    """Every solve takes 70 ms of simulated time (the workers' solves overlap, as on as
    many CPUs)."""

    clock: SimulatedClock

    def solve(self):  # type: ignore[override]
        type(self).clock.sleep(0.07)
        return super().solve()


_slow = controllers_as(_Slow)


def test_near_the_deadline_admm_stops_early_and_every_vehicle_still_gets_its_input(paper) -> None:
    n = paper.initial_state.n
    admm = dataclasses.replace(paper.admm, epsilon=1e-9, max_iterations=50)  # never converges
    clock = _Slow.clock = SimulatedClock(n + 1)
    threaded = ThreadedDmpc(paper.flock, admm, n, clock=clock, controllers=_slow)
    try:
        x = paper.initial_state.stacked()
        warm = threaded.step(
            {i: x[i] for i in range(n)},
            paper.reference,
            paper.obstacles,
            deadline_s=clock() + 60.0,
        )
        assert warm.iterations == 50  # time enough for all 50 (3.5 s)
        start = clock()
        res = threaded.step(
            {i: x[i] for i in range(n)}, paper.reference, paper.obstacles, deadline_s=start + 0.25
        )
        # Iterating on, the fourth iteration would end at 0.28 s, after the deadline: it
        # stopped after some while every result could still come in time.
        assert set(res.inputs) == set(range(n)) and not res.late
        assert 1 < res.iterations < 50
        assert clock() <= start + 0.25
    finally:
        threaded.close()


class _StallsOnce(LocalController):
    """Its second step's solve takes 0.35 s of simulated time (three and a half control
    periods)."""

    steps = 0
    clock: SimulatedClock

    def begin_step(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        type(self).steps += 1
        return super().begin_step(*args, **kwargs)

    def solve(self):  # type: ignore[override]
        if type(self).steps == 2:
            type(self).clock.sleep(0.35)
            type(self).steps += 100  # once
        return super().solve()


_third_stalls_once = controllers_as(_StallsOnce, [2])


def test_a_worker_that_fell_behind_skips_the_steps_that_are_over(paper) -> None:
    n = paper.initial_state.n
    _StallsOnce.steps = 0
    clock = _StallsOnce.clock = SimulatedClock(n + 1)
    threaded = ThreadedDmpc(paper.flock, paper.admm, n, clock=clock, controllers=_third_stalls_once)
    try:
        x = paper.initial_state.stacked()
        states = {i: x[i] for i in range(n)}
        late = []
        for _ in range(5):  # 0.1 s steps, as the station runs them; the stall is in the 2nd
            res = threaded.step(states, paper.reference, paper.obstacles, deadline_s=clock() + 0.1)
            late.append(res.late)
        # Stalled from t = 0 (step 1) to 0.35: late in steps 1-3, with nobody else; in
        # step 4 (deadline 0.4) it answers.
        assert late == [(), (2,), (2,), (2,), ()]
        # When it woke, steps 2 and 3 (deadlines 0.2 and 0.3) were over: skipped, not
        # computed; nobody else skipped anything.
        assert threaded.skipped == {i: 2 if i == 2 else 0 for i in range(n)}
        res = threaded.step(states, paper.reference, paper.obstacles, deadline_s=clock() + 2.0)
        assert not res.late and set(res.inputs) == set(range(n))  # caught up at once
        assert _StallsOnce.steps - 100 == 4  # steps 0, 1, 4 and 5
    finally:
        threaded.close()
