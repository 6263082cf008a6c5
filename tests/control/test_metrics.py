"""Flocking indices on small cases computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from groundstation.control.metrics import (
    RunMetrics,
    deviation_energy,
    max_input,
    max_speed,
    min_obstacle_clearance,
    min_obstacle_distance,
    min_pairwise_distance,
    proximity_edges,
    q_weights,
    summarize,
    time_series,
    tracking_error,
)
from groundstation.control.params import FlockParams
from groundstation.control.types import ControlStats, Obstacle, Reference, StepRecord
from groundstation.errors import ModelError

# ----------------------------------------------------------------------------- (15)


def test_tracking_error_by_hand() -> None:
    # m = 1: x_i = [q_i, p_i]; reference [0, 0].
    x = np.array([[3.0, 4.0], [0.0, 0.0]])
    ref = np.zeros(2)
    assert tracking_error(x, ref, np.ones(2)) == pytest.approx(2.5)  # (5 + 0) / 2
    # Q = diag(4, 1): sqrt(4·9 + 16) = sqrt(52); the norm is not squared.
    assert tracking_error(x, ref, np.array([4.0, 1.0])) == pytest.approx(math.sqrt(52) / 2)
    # Offsets from a non-zero reference.
    x2 = np.array([[1.0, 2.0, 1.0, 1.0], [1.0, 0.0, 1.0, 1.0]])
    ref2 = np.array([1.0, 1.0, 1.0, 1.0])
    assert tracking_error(x2, ref2, np.ones(4)) == pytest.approx(1.0)


def test_q_weights_layout() -> None:
    flock = FlockParams(dim=3, q_position=2.0, q_velocity=0.5)
    assert q_weights(flock).tolist() == [2.0, 2.0, 2.0, 0.5, 0.5, 0.5]


def test_tracking_error_refuses_bad_shapes() -> None:
    with pytest.raises(ModelError):
        tracking_error(np.zeros((2, 4)), np.zeros(2), np.ones(2))
    with pytest.raises(ModelError):
        tracking_error(np.zeros((2, 4)), np.zeros(4), np.ones(3))
    with pytest.raises(ModelError):
        tracking_error(np.zeros((2, 4)), np.zeros(4), -np.ones(4))


# ----------------------------------------------------------------------------- (4)


def test_edges_are_strictly_below_r_comm() -> None:
    q = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [5.0, 5.0]])
    assert proximity_edges(q, 1.0) == ()  # d = r_c is not an edge
    assert proximity_edges(q, 1.0 + 1e-9) == ((0, 1), (1, 2))
    assert proximity_edges(q, 2.5) == ((0, 1), (0, 2), (1, 2))
    assert proximity_edges(q[:1], 10.0) == ()
    assert all(isinstance(i, int) and isinstance(j, int) for i, j in proximity_edges(q, 3))


@settings(max_examples=50, deadline=None)
@given(
    q=arrays(
        np.float64,
        st.tuples(st.integers(0, 7), st.sampled_from([2, 3])),
        elements=st.floats(-10, 10),
    ),
    r=st.floats(0.1, 20.0),
)
def test_edges_match_a_double_loop(q: np.ndarray, r: float) -> None:
    expected = tuple(
        (i, j)
        for i in range(q.shape[0])
        for j in range(i + 1, q.shape[0])
        if np.linalg.norm(q[i] - q[j]) < r
    )
    assert proximity_edges(q, r) == expected


# ----------------------------------------------------------------------------- v(k)


def test_deviation_energy_counts_each_edge_twice() -> None:
    q = np.array([[0.0, 0.0], [3.0, 0.0]])
    edges = proximity_edges(q, 4.0)
    assert edges == ((0, 1),)
    # Σ_i Σ_{j∈N_i} (d - r_n)² = (3-1)² from 0's side + (3-1)² from 1's side = 8;
    # |E| = 1, so v = 8 / (1 + 1) = 4 (one-sided counting would give 2).
    assert deviation_energy(q, edges, 1.0) == pytest.approx(4.0)


def test_deviation_energy_triangle() -> None:
    # 3-4-5 triangle, r_n = 3, all three edges: deviations 0, 1, 2.
    q = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    edges = ((0, 1), (0, 2), (1, 2))
    assert deviation_energy(q, edges, 3.0) == pytest.approx(2 * (0 + 1 + 4) / 4)
    assert deviation_energy(q, (), 3.0) == 0.0


# ----------------------------------------------------------------------------- extrema


def test_min_pairwise_distance() -> None:
    q = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    assert min_pairwise_distance(q) == pytest.approx(3.0)
    assert min_pairwise_distance(q[:1]) == math.inf


def test_obstacle_distance_and_clearance() -> None:
    q = np.array([[0.0, 0.0], [10.0, 0.0]])
    obstacles = (
        Obstacle(np.array([0.0, 5.0]), np.zeros(2), 4.0),  # 5 from vehicle 0, clearance 1
        Obstacle(np.array([13.0, 4.0]), np.zeros(2), 6.0),  # 5 from vehicle 1, clearance -1
    )
    assert min_obstacle_distance(q, obstacles) == pytest.approx(5.0)
    assert min_obstacle_clearance(q, obstacles) == pytest.approx(-1.0)
    assert min_obstacle_clearance(q, obstacles[:1]) == pytest.approx(1.0)
    assert min_obstacle_distance(q, ()) == math.inf
    assert min_obstacle_clearance(q, ()) == math.inf


def test_max_speed_and_input() -> None:
    v = np.array([[3.0, 4.0], [1.0, 0.0]])
    assert max_speed(v) == pytest.approx(5.0)
    assert max_input(np.array([[0.0, -2.0], [1.0, 1.0]])) == pytest.approx(2.0)
    assert max_speed(np.zeros((0, 2))) == 0.0


# ----------------------------------------------------------------------------- summary


FLOCK = FlockParams(
    dim=2, max_speed_mps=3.0, max_accel_mps2=2.0, r_sep_m=1.0, r_comm_m=1.5, r_obs_m=1.0
)


def _record(
    k: int,
    q: list[list[float]],
    p: list[list[float]],
    u: list[list[float]],
    stats: ControlStats,
    obstacles: tuple[Obstacle, ...] = (),
) -> StepRecord:
    position = np.array(q)
    return StepRecord(
        k=k,
        t_s=0.1 * k,
        position_m=position,
        velocity_mps=np.array(p),
        input_mps2=np.array(u),
        reference=Reference(np.zeros(2), np.zeros(2)),
        obstacles=obstacles,
        edges=proximity_edges(position, FLOCK.r_comm_m),
        stats=stats,
        fallback_mask=np.zeros(len(q), dtype=bool),
    )


def _records() -> list[StepRecord]:
    obstacle = Obstacle(np.array([0.0, 3.0]), np.zeros(2), 1.0)
    return [
        # k=0: d = 1.2, no violations; e = (0 + 1.2) / 2 = 0.6.
        _record(
            0,
            [[0, 0], [1.2, 0]],
            [[0, 0], [0, 0]],
            [[0, 0], [0, 0]],
            ControlStats(iterations=4, residual=0.05, compute_ms=10.0, solver_ms=6.0),
            (obstacle,),
        ),
        # k=1: d = 0.95 (violation unless α >= 0.05); speed 3.5 > 3; obstacle 2 away.
        _record(
            1,
            [[0, 0], [0.95, 0]],
            [[3.5, 0], [0, 0]],
            [[0, 0], [0, 2.0]],
            ControlStats(
                iterations=10,
                residual=0.3,
                converged=False,
                compute_ms=20.0,
                solver_ms=8.0,
                fallbacks=1,
                infeasible=2,
            ),
            (obstacle,),
        ),
        # k=2: vehicle 1 inside the obstacle (0.5 from its centre), input 2.5 > 2.
        _record(
            2,
            [[0, 0], [0, 2.5]],
            [[0, 0], [0, 0]],
            [[2.5, 0], [0, 0]],
            ControlStats(iterations=1, residual=0.0, compute_ms=30.0, solver_ms=10.0),
            (obstacle,),
        ),
        # k=3..4: far apart, no edges.
        _record(
            3,
            [[0, -5], [4, 0]],
            [[0, 0], [0, 0]],
            [[0, 0], [0, 0]],
            ControlStats(iterations=2, compute_ms=40.0, solver_ms=12.0),
        ),
        _record(
            4,
            [[0, -5], [5, 0]],
            [[0, 0], [0, 0]],
            [[0, 0], [0, 0]],
            ControlStats(iterations=3, compute_ms=1000.0, solver_ms=14.0),
        ),
    ]


def test_summarize_by_hand() -> None:
    m = summarize(_records(), FLOCK)
    assert isinstance(m, RunMetrics)
    assert m.steps == 5
    assert m.min_separation_m == pytest.approx(0.95)
    assert m.separation_violations == 1
    assert m.min_obstacle_distance_m == pytest.approx(0.5)
    assert m.min_obstacle_clearance_m == pytest.approx(-0.5)
    assert m.obstacle_violations == 1
    assert m.max_speed_mps == pytest.approx(3.5)
    assert m.speed_violations == 1
    assert m.max_input_mps2 == pytest.approx(2.5)
    assert m.input_violations == 1  # exactly ū at k=1 is not a violation
    # e(k) with Q = I and reference 0: positions only, velocities add at k=1.
    e4 = (5.0 + 5.0) / 2
    assert m.final_tracking_error == pytest.approx(e4)
    assert m.tail_tracking_error == pytest.approx(e4)  # last 20 % of 5 samples = 1 sample
    # v(k): k=0 one edge (1.2-1)²·2/2 = 0.04; k=1 (0.95-1)²·2/2 = 0.0025; others 0.
    assert m.mean_deviation_energy == pytest.approx((0.04 + 0.0025) / 5)
    assert m.mean_edges == pytest.approx(2 / 5)
    assert m.mean_iterations == pytest.approx(4.0)
    assert m.max_iterations == 10
    assert m.max_residual == pytest.approx(0.3)
    assert m.total_fallbacks == 1 and m.total_infeasible == 2
    assert m.median_compute_ms == pytest.approx(30.0)
    assert m.p95_compute_ms == pytest.approx(np.percentile([10, 20, 30, 40, 1000], 95))
    assert m.median_solver_ms == pytest.approx(10.0)


def test_summarize_alpha_relaxes_separation_only() -> None:
    assert summarize(_records(), FLOCK, alpha_m=0.05 + 1e-6).separation_violations == 0
    assert summarize(_records(), FLOCK, alpha_m=0.04).separation_violations == 1
    assert summarize(_records(), FLOCK, alpha_m=1.0).obstacle_violations == 1


def test_summarize_tolerances() -> None:
    stats = ControlStats()
    exact = [
        _record(
            0,
            [[0, 0], [1.0 - 5e-10, 0]],
            [[3.0 + 5e-7, 0], [0, 0]],
            [[2.0 + 5e-7, 0], [0, 0]],
            stats,
        ),
    ]
    m = summarize(exact, FLOCK)
    assert (m.separation_violations, m.speed_violations, m.input_violations) == (0, 0, 0)


def test_summarize_refuses_empty_and_bad_alpha() -> None:
    with pytest.raises(ModelError):
        summarize([], FLOCK)
    with pytest.raises(ModelError):
        summarize(_records(), FLOCK, alpha_m=-0.1)


def test_time_series_by_hand() -> None:
    records = _records()
    ts = time_series(records, FLOCK)
    assert set(ts) == {
        "k",
        "t_s",
        "tracking_error",
        "deviation_energy",
        "edges",
        "min_separation_m",
        "min_obstacle_distance_m",
        "max_speed_mps",
        "max_input_mps2",
    }
    assert all(v.shape == (5,) and not v.flags.writeable for v in ts.values())
    assert ts["k"].tolist() == [0, 1, 2, 3, 4]
    assert ts["edges"].tolist() == [1, 1, 0, 0, 0]
    np.testing.assert_allclose(ts["tracking_error"][0], 0.6)
    np.testing.assert_allclose(ts["tracking_error"][1], (3.5 + 0.95) / 2)
    np.testing.assert_allclose(ts["deviation_energy"][:2], [0.04, 0.0025])
    np.testing.assert_allclose(
        ts["min_separation_m"], [1.2, 0.95, 2.5, math.hypot(4, 5), math.hypot(5, 5)]
    )
    assert ts["min_obstacle_distance_m"][3] == math.inf
    np.testing.assert_allclose(ts["max_speed_mps"], [0, 3.5, 0, 0, 0])
    np.testing.assert_allclose(ts["max_input_mps2"], [0, 2.0, 2.5, 0, 0])
