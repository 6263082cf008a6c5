"""The double-integrator simulator against its closed form and the matrices of (3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.types import FlockState, Obstacle
from groundstation.errors import ModelError
from sim.flock import advance_obstacles, step_flock


def _state(n: int = 3, m: int = 2, seed: int = 0) -> FlockState:
    rng = np.random.default_rng(seed)
    return FlockState(rng.normal(size=(n, m)), rng.normal(size=(n, m)))


@pytest.mark.parametrize("m", [2, 3])
def test_constant_input_matches_closed_form(m: int) -> None:
    ts = 0.1
    state0 = _state(4, m)
    u = np.random.default_rng(1).normal(size=(4, m))
    state = state0
    for k in range(1, 26):
        state = step_flock(state, u, ts)
        t = k * ts
        # Exact solution of q'' = u with constant u (ZOH is exact for a double integrator).
        q = state0.position_m + t * state0.velocity_mps + 0.5 * t * t * u
        p = state0.velocity_mps + t * u
        np.testing.assert_allclose(state.position_m, q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(state.velocity_mps, p, rtol=0, atol=1e-12)


def test_varying_input_matches_paper_matrices() -> None:
    ts, m, n = 0.2, 2, 3
    a = np.kron(np.array([[1.0, ts], [0.0, 1.0]]), np.eye(m))
    b = np.kron(np.array([[ts * ts / 2.0], [ts]]), np.eye(m))
    rng = np.random.default_rng(2)
    state = _state(n, m)
    x = state.stacked()  # (n, 2m) rows [q_i, p_i]
    for _ in range(10):
        u = rng.uniform(-2.0, 2.0, size=(n, m))
        state = step_flock(state, u, ts)
        x = x @ a.T + u @ b.T  # (3) per vehicle
        np.testing.assert_allclose(state.stacked(), x, rtol=0, atol=1e-12)


def test_one_step_by_hand() -> None:
    state = FlockState(np.array([[1.0, 2.0]]), np.array([[3.0, -1.0]]))
    out = step_flock(state, np.array([[2.0, 4.0]]), 0.5)
    # q + T p + T²/2 u = [1 + 1.5 + 0.25, 2 - 0.5 + 0.5]; p + T u = [4, 1].
    assert out.position_m.tolist() == [[2.75, 2.0]]
    assert out.velocity_mps.tolist() == [[4.0, 1.0]]
    assert not out.position_m.flags.writeable
    assert state.position_m.tolist() == [[1.0, 2.0]]  # input state untouched


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_refused(bad: float) -> None:
    state = _state()
    u = np.zeros((3, 2))
    u[1, 0] = bad
    with pytest.raises(ModelError):
        step_flock(state, u, 0.1)


@pytest.mark.parametrize("shape", [(2, 2), (3, 3), (6,), (3, 2, 1)])
def test_wrong_input_shape_is_refused(shape: tuple[int, ...]) -> None:
    with pytest.raises(ModelError):
        step_flock(_state(), np.zeros(shape), 0.1)


@pytest.mark.parametrize("ts", [0.0, -0.1, math.nan, math.inf, True, "0.1"])
def test_bad_sample_time_is_refused(ts: object) -> None:
    with pytest.raises(ModelError):
        step_flock(_state(), np.zeros((3, 2)), ts)  # type: ignore[arg-type]


def test_non_finite_state_is_refused() -> None:
    state = FlockState(np.array([[math.nan, 0.0]]), np.zeros((1, 2)))
    with pytest.raises(ModelError):
        step_flock(state, np.zeros((1, 2)), 0.1)


def test_advance_obstacles() -> None:
    moving = Obstacle(np.array([4.5, 4.5]), np.array([-0.1, -0.1]), 0.25)
    static = Obstacle(np.array([40.0, 40.0]), np.zeros(2), 5.0)
    out = advance_obstacles((moving, static), 2.0)
    assert len(out) == 2
    np.testing.assert_allclose(out[0].position_m, [4.3, 4.3])
    np.testing.assert_allclose(out[0].velocity_mps, [-0.1, -0.1])
    assert out[0].radius_m == 0.25
    assert out[1].position_m.tolist() == [40.0, 40.0]
    assert advance_obstacles((), 0.1) == ()
    assert advance_obstacles([moving], 0.0)[0].position_m.tolist() == [4.5, 4.5]
    with pytest.raises(ModelError):
        advance_obstacles((moving,), -0.1)
    with pytest.raises(ModelError):
        advance_obstacles((moving,), math.nan)
