"""The cost gap of DMPC's plans to centralized MPC at the same step."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from groundstation.control.centralized import CentralizedController
from groundstation.control.dmpc import DmpcController
from groundstation.control.gap import CentralizedGap, CostGap
from groundstation.errors import ModelError
from sim.runner import run_scenario
from sim.scenario import load_builtin, with_overrides


def test_centralized_mpcs_own_plan_has_no_gap() -> None:
    sc = load_builtin("paper")
    n = sc.initial_state.n
    central = CentralizedController(sc.flock, n)
    result = run_scenario(sc, central, steps=40)
    last = result.records[-1]
    state = dataclasses.replace(
        sc.initial_state, position_m=last.position_m, velocity_mps=last.velocity_mps
    )
    # Its plan of the last step, from the state it was computed at.
    plan = np.array(central._inputs)
    gap = CentralizedGap(sc.flock, n).evaluate(39, state, last.reference, last.obstacles, plan)
    assert math.isfinite(gap.centralized_cost) and gap.centralized_cost > 0.0
    assert abs(gap.relative) < 1e-3


def test_a_loose_dmpc_flock_costs_more_than_centralized() -> None:
    # ρ = 1000 with the paper's early stop (12): the flock settles loose (paper-notes).
    sc = with_overrides(load_builtin("paper"), rho=1000.0)
    n = sc.initial_state.n
    dmpc = DmpcController(sc.flock, sc.admm, n)
    records = []
    run_scenario(sc, dmpc, steps=150, on_step=records.append)
    last = records[-1]
    plans = np.stack([r.nominal_mps2 for r in dmpc.last_results])
    state = dataclasses.replace(
        sc.initial_state, position_m=last.position_m, velocity_mps=last.velocity_mps
    )
    gap = CentralizedGap(sc.flock, n).evaluate(149, state, last.reference, last.obstacles, plans)
    assert gap.relative > 0.01
    assert gap.dmpc_cost > gap.centralized_cost


def test_the_gap_refuses_plans_of_the_wrong_size_and_nan() -> None:
    sc = load_builtin("paper")
    gap = CentralizedGap(sc.flock, sc.initial_state.n)
    h, m = sc.flock.horizon, sc.flock.dim
    with pytest.raises(ModelError, match="cost gap for 10 vehicles"):
        gap.evaluate(0, sc.initial_state, sc.reference, sc.obstacles, np.zeros((9, h, m)))
    bad = np.zeros((10, h, m))
    bad[3, 2, 0] = np.nan
    with pytest.raises(ModelError, match="NaN"):
        gap.evaluate(0, sc.initial_state, sc.reference, sc.obstacles, bad)


def test_a_gap_without_a_centralized_solution_is_nan() -> None:
    assert math.isnan(CostGap(0, 3.0, math.nan, 1.0).relative)
    assert CostGap(0, 3.0, 2.0, 1.0).relative == pytest.approx(0.5)
