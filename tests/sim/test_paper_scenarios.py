"""The paper's simulation (Sec. VI-A) end to end: 300 steps of each controller."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from groundstation.control.factory import make_controller
from groundstation.control.metrics import time_series
from groundstation.control.model import DoubleIntegrator, lemma1_bounds
from sim.runner import RunResult, run_scenario
from sim.scenario import load_builtin

pytestmark = pytest.mark.slow


def _run(controller: str, stop: str | None = None) -> RunResult:
    sc = load_builtin("paper")
    admm = sc.admm if stop is None else dataclasses.replace(sc.admm, stop=stop)
    return run_scenario(sc, make_controller(controller, sc.flock, admm, sc.initial_state.n))


def _assert_limits(result: RunResult) -> None:
    f = result.scenario.flock
    m = result.metrics
    assert m.steps == 300
    assert m.max_speed_mps <= f.max_speed_mps + 1e-6
    assert m.max_input_mps2 <= f.max_accel_mps2 + 1e-6
    assert m.obstacle_violations == 0


def _assert_limits_and_tracking(result: RunResult) -> None:
    _assert_limits(result)
    f = result.scenario.flock
    # Every vehicle tracks the same point, so e(k) settles to the size of the packed
    # flock rather than to zero: steady over the last fifth of the run, well below e(0).
    e = time_series(result.records, f)["tracking_error"]
    tail = e[-60:]
    assert tail.max() - tail.min() < 0.2 * tail.mean()
    assert tail.mean() < 0.5 * e[0] + 5.0
    # The flock's centroid follows the moving reference.
    last = result.records[-1]
    assert np.linalg.norm(last.position_m.mean(axis=0) - last.reference.position_m) < 3.0


def test_centralized_mpc_flies_the_paper_scenario_without_a_violation() -> None:
    result = _run("centralized")
    _assert_limits_and_tracking(result)
    assert result.metrics.min_separation_m >= result.scenario.flock.r_sep_m - 1e-6
    assert result.metrics.total_fallbacks == 0


@pytest.mark.parametrize("stop", ["global", "local"])
def test_dmpc_flies_the_paper_scenario_within_limits_and_without_fallback(stop: str) -> None:
    result = _run("dmpc", stop)
    if stop == "global":
        _assert_limits_and_tracking(result)
    else:
        # With the local stop the flock does not settle within 300 steps (e(k) still
        # rises at the end; docs/paper-notes.md, "The stop criterion (12)"), so only the
        # limits and the separation are asserted.
        _assert_limits(result)
    assert result.metrics.total_fallbacks == 0
    assert result.metrics.total_infeasible == 0
    ctrl_alpha = lemma1_bounds(
        DoubleIntegrator(result.scenario.flock.dim, result.scenario.flock.sample_time_s),
        result.scenario.admm.epsilon,
    ).alpha_m
    # Zero collisions: every pairwise distance >= r_n - α at every sample.
    assert result.metrics.min_separation_m >= result.scenario.flock.r_sep_m - ctrl_alpha


def test_olfati_saber_reports_its_separations() -> None:
    result = _run("olfati-saber")
    f = result.scenario.flock
    m = result.metrics
    assert m.max_input_mps2 <= f.max_accel_mps2 + 1e-6
    assert m.max_speed_mps <= f.max_speed_mps + 1e-6
    series = time_series(result.records, f)["min_separation_m"]
    assert series.shape == (300,)
    assert np.isfinite(m.min_separation_m) and m.min_separation_m > 0.0
