"""Closed-loop runs with controllers written here, and refusal of broken controllers."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
import pytest

from groundstation.control.base import FlockController
from groundstation.control.metrics import proximity_edges
from groundstation.control.types import (
    ControlOutput,
    ControlStats,
    FlockState,
    Obstacle,
    Reference,
    StepRecord,
)
from groundstation.errors import ConfigError, ModelError
from sim.flock import step_flock
from sim.runner import RunResult, run_scenario
from sim.scenario import Scenario, load_builtin, scenario_from_mapping


class ZeroInput:
    """Applies no acceleration; counts resets and steps."""

    name = "zero"

    def __init__(self) -> None:
        self.resets = 0
        self.steps = 0

    def step(
        self, state: FlockState, reference: Reference, obstacles: Sequence[Obstacle]
    ) -> ControlOutput:
        self.steps += 1
        return ControlOutput(np.zeros_like(state.position_m), ControlStats(iterations=1))

    def reset(self) -> None:
        self.resets += 1
        self.steps = 0


class SaturatedPD:
    """u_i = sat_ū(-k_p (q_i - q_r) - k_d (p_i - p_r)), saturated in 2-norm."""

    name = "saturated-pd"

    def __init__(self, max_accel_mps2: float, kp: float = 1.0, kd: float = 2.0) -> None:
        self.max_accel_mps2 = max_accel_mps2
        self.kp = kp
        self.kd = kd

    def step(
        self, state: FlockState, reference: Reference, obstacles: Sequence[Obstacle]
    ) -> ControlOutput:
        u = -self.kp * (state.position_m - reference.position_m) - self.kd * (
            state.velocity_mps - reference.velocity_mps
        )
        norm = np.linalg.norm(u, axis=1, keepdims=True)
        scale = np.minimum(1.0, self.max_accel_mps2 / np.maximum(norm, 1e-12))
        return ControlOutput(u * scale, ControlStats(iterations=1))

    def reset(self) -> None:
        pass


class Broken:
    """Returns a fixed (bad) input at step ``when``, zeros before."""

    name = "broken"

    def __init__(self, bad: np.ndarray, when: int = 2) -> None:
        self.bad = bad
        self.when = when
        self.k = 0

    def step(
        self, state: FlockState, reference: Reference, obstacles: Sequence[Obstacle]
    ) -> ControlOutput:
        k, self.k = self.k, self.k + 1
        if k == self.when:
            return ControlOutput(self.bad, ControlStats())
        return ControlOutput(np.zeros_like(state.position_m), ControlStats())

    def reset(self) -> None:
        self.k = 0


def _single_vehicle() -> Scenario:
    return scenario_from_mapping(
        {
            "scenario": {"name": "one", "steps": 200},
            "flock": {"r_sep_m": 1.0, "r_comm_m": 2.0},
            "reference": {"position_m": [0.0, 0.0], "velocity_mps": [1.0, 0.5]},
            "vehicles": {"positions_m": [[-8.0, 6.0]]},
        },
        "<test>",
    )


def test_protocol_is_satisfied() -> None:
    controllers: list[FlockController] = [ZeroInput(), SaturatedPD(2.0)]
    assert [c.name for c in controllers] == ["zero", "saturated-pd"]


def test_zero_input_run_records_every_step() -> None:
    scenario = load_builtin("experiment")
    controller = ZeroInput()
    controller.steps = 99  # state from an earlier "run"
    seen: list[StepRecord] = []
    result = run_scenario(scenario, controller, steps=25, on_step=seen.append)
    assert isinstance(result, RunResult)
    assert controller.resets == 1 and controller.steps == 25
    assert result.controller_name == "zero"
    assert result.scenario is scenario
    assert len(result.records) == 25 and list(result.records) == seen
    assert [r.k for r in result.records] == list(range(25))
    assert result.records[10].t_s == pytest.approx(1.0)
    # Vehicles at rest stay put; the reference and the obstacle move at constant velocity.
    for r in result.records:
        np.testing.assert_array_equal(r.position_m, scenario.initial_state.position_m)
        np.testing.assert_allclose(r.reference.position_m, [2.0 + 0.01 * r.k] * 2)
        np.testing.assert_allclose(r.obstacles[0].position_m, [4.5 - 0.01 * r.k] * 2)
        assert r.edges == proximity_edges(r.position_m, scenario.flock.r_comm_m)
    assert result.metrics.steps == 25
    assert result.metrics.max_input_mps2 == 0.0


def test_default_length_is_the_scenarios() -> None:
    scenario = load_builtin("experiment")
    assert len(run_scenario(scenario, ZeroInput()).records) == scenario.steps


def test_saturated_pd_run_tracks_and_respects_the_bound() -> None:
    scenario = _single_vehicle()
    controller = SaturatedPD(scenario.flock.max_accel_mps2)
    result = run_scenario(scenario, controller)
    records = result.records
    assert len(records) == 200
    # The records chain through the simulator exactly.
    for before, after in itertools.pairwise(records):
        state = step_flock(
            FlockState(before.position_m, before.velocity_mps),
            before.input_mps2,
            scenario.flock.sample_time_s,
        )
        np.testing.assert_allclose(after.position_m, state.position_m, atol=1e-12)
    norms = [float(np.linalg.norm(r.input_mps2)) for r in records]
    assert max(norms) == pytest.approx(scenario.flock.max_accel_mps2)  # it did saturate
    assert result.metrics.input_violations == 0
    assert result.metrics.final_tracking_error < 1e-2
    first = np.linalg.norm(records[0].position_m[0] - records[0].reference.position_m)
    assert first == pytest.approx(10.0)


def test_saturated_pd_flock_paper_short() -> None:
    scenario = load_builtin("paper")
    result = run_scenario(scenario, SaturatedPD(scenario.flock.max_accel_mps2), steps=30)
    assert len(result.records) == 30
    assert result.metrics.max_input_mps2 <= scenario.flock.max_accel_mps2 * (1 + 1e-9)


@pytest.mark.parametrize(
    "bad",
    [
        np.array([[math.nan, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]),
        np.array([[0.0, 0.0], [0.0, math.inf], [0.0, 0.0], [0.0, 0.0]]),
        np.array([[0.0, 0.0], [0.0, 0.0], [0.15, 0.15], [0.0, 0.0]]),  # |u| = 0.21 > 0.2
        np.zeros((3, 2)),
        np.zeros((4, 3)),
    ],
    ids=["nan", "inf", "over-limit", "too-few-vehicles", "wrong-dim"],
)
def test_broken_controller_raises_naming_it(bad: np.ndarray) -> None:
    scenario = load_builtin("experiment")
    seen: list[StepRecord] = []
    with pytest.raises(ModelError, match="broken") as info:
        run_scenario(scenario, Broken(bad, when=2), on_step=seen.append)
    assert "k=2" in str(info.value)
    assert len(seen) == 2  # the bad step is never recorded nor applied


def test_input_exactly_at_the_bound_is_accepted() -> None:
    scenario = load_builtin("experiment")
    u = np.zeros((4, 2))
    u[0] = [0.2 * math.cos(0.3), 0.2 * math.sin(0.3)]
    result = run_scenario(scenario, Broken(u, when=0), steps=3)
    assert len(result.records) == 3


@pytest.mark.parametrize("steps", [0, -1, True])
def test_bad_steps_argument(steps: int) -> None:
    with pytest.raises(ConfigError) as info:
        run_scenario(load_builtin("experiment"), ZeroInput(), steps=steps)
    assert (info.value.path, info.value.key) == ("<arguments>", "steps")
