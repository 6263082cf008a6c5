"""The model (3), the terminal design (App. A) and Lemma 1 against independent algebra."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.model import (
    DoubleIntegrator,
    Lemma1Bounds,
    TerminalDesign,
    admm_adjustments,
    assumption2_holds,
    assumption2_message,
    lemma1_bounds,
    stage_weights,
    terminal_design,
)
from groundstation.control.params import AdmmParams, FlockParams

# ------------------------------------------------------------------------------- (3)


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("ts", [0.1, 0.5])
def test_matrices_match_closed_form(m: int, ts: float) -> None:
    model = DoubleIntegrator(m, ts)
    # x = [q; p]: q+ = q + T_s p + T_s²/2 u, p+ = p + T_s u, axis by axis.
    a = np.eye(2 * m)
    b = np.zeros((2 * m, m))
    for axis in range(m):
        a[axis, m + axis] = ts
        b[axis, axis] = ts * ts / 2.0
        b[m + axis, axis] = ts
    np.testing.assert_array_equal(model.a, a)
    np.testing.assert_array_equal(model.b, b)
    assert model.nx == 2 * m
    assert not model.a.flags.writeable and not model.b.flags.writeable


@pytest.mark.parametrize("m", [2, 3])
def test_step_is_the_double_integrator(m: int) -> None:
    ts = 0.2
    model = DoubleIntegrator(m, ts)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 2 * m))
    u = rng.normal(size=(5, m))
    nxt = model.step(x, u)
    q, p = x[:, :m], x[:, m:]
    np.testing.assert_allclose(nxt[:, :m], q + ts * p + 0.5 * ts * ts * u, atol=1e-14)
    np.testing.assert_allclose(nxt[:, m:], p + ts * u, atol=1e-14)


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("horizon", [1, 2, 7])
def test_prediction_matches_rolling_the_model_forward(m: int, horizon: int) -> None:
    model = DoubleIntegrator(m, 0.1)
    phi, gamma = model.prediction(horizon)
    assert phi.shape == (horizon * 2 * m, 2 * m)
    assert gamma.shape == (horizon * 2 * m, horizon * m)
    rng = np.random.default_rng(horizon)
    for _ in range(3):
        x0 = rng.normal(size=2 * m)
        u = rng.normal(size=(horizon, m))
        x = x0
        rolled = []
        for t in range(horizon):
            x = model.a @ x + model.b @ u[t]
            rolled.append(x)
        np.testing.assert_allclose(phi @ x0 + gamma @ u.reshape(-1), np.concatenate(rolled))
    # Causality: x(t) does not depend on u(s) for s >= t.
    for t in range(1, horizon + 1):
        block = gamma[(t - 1) * 2 * m : t * 2 * m, t * m :]
        assert not np.any(block)


# ------------------------------------------------------------------------- App. A

_DESIGNS = [
    # (m, T_s, q_p, q_v, r)
    (2, 0.1, 1.0, 1.0, 0.1),
    (3, 0.1, 1.0, 1.0, 0.1),
    (2, 0.05, 10.0, 0.5, 1.0),
    (2, 0.5, 0.1, 2.0, 0.01),
    (3, 1.0, 3.0, 0.0, 5.0),
]


def _design(
    m: int, ts: float, qp: float, qv: float, r: float
) -> tuple[DoubleIntegrator, TerminalDesign]:
    model = DoubleIntegrator(m, ts)
    q, rr = stage_weights(
        FlockParams(dim=m, sample_time_s=ts, q_position=qp, q_velocity=qv, r_input=r)
    )
    return model, terminal_design(model, q, rr)


def test_stage_weights_layout() -> None:
    q, r = stage_weights(FlockParams(dim=3, q_position=2.0, q_velocity=0.5, r_input=0.25))
    np.testing.assert_array_equal(q, np.diag([2.0, 2.0, 2.0, 0.5, 0.5, 0.5]))
    np.testing.assert_array_equal(r, 0.25 * np.eye(3))


@pytest.mark.parametrize(("m", "ts", "qp", "qv", "r"), _DESIGNS)
def test_closed_loop_is_schur_stable(m: int, ts: float, qp: float, qv: float, r: float) -> None:
    model, term = _design(m, ts, qp, qv, r)
    acl = model.a + model.b @ term.k
    assert np.max(np.abs(np.linalg.eigvals(acl))) < 1.0
    # The open loop is not (double eigenvalue 1): the gain really does the work.
    assert np.max(np.abs(np.linalg.eigvals(model.a))) == pytest.approx(1.0)


@pytest.mark.parametrize(("m", "ts", "qp", "qv", "r"), _DESIGNS)
def test_reference_gain_cancels_on_any_reference(
    m: int, ts: float, qp: float, qv: float, r: float
) -> None:
    model, term = _design(m, ts, qp, qv, r)
    rng = np.random.default_rng(3)
    for _ in range(10):
        x_r = rng.normal(scale=50.0, size=2 * m)
        np.testing.assert_allclose(model.b @ (term.k + term.g) @ x_r, 0.0, atol=1e-9)


@pytest.mark.parametrize(("m", "ts", "qp", "qv", "r"), _DESIGNS)
def test_xi_is_negative_semidefinite(m: int, ts: float, qp: float, qv: float, r: float) -> None:
    model, term = _design(m, ts, qp, qv, r)
    xi = term.xi(model)
    np.testing.assert_allclose(xi, xi.T, atol=1e-8 * max(1.0, np.abs(term.p).max()))
    assert np.max(np.linalg.eigvalsh(0.5 * (xi + xi.T))) <= 0.0
    # P is a proper terminal weight: symmetric positive definite.
    np.testing.assert_array_equal(term.p, term.p.T)
    assert np.min(np.linalg.eigvalsh(term.p)) > 0.0


@pytest.mark.parametrize(("m", "ts", "qp", "qv", "r"), _DESIGNS)
def test_terminal_cost_decreases_along_the_terminal_controller(
    m: int, ts: float, qp: float, qv: float, r: float
) -> None:
    # Ξ ≼ 0 means V(e) = eᵀPe decreases by at least eᵀ(Q + 2KᵀRK)e along e+ = (A+BK)e.
    model, term = _design(m, ts, qp, qv, r)
    acl = model.a + model.b @ term.k
    rng = np.random.default_rng(4)
    for _ in range(10):
        e = rng.normal(size=2 * m)
        stage = e @ term.q @ e + 2.0 * e @ term.k.T @ term.r @ term.k @ e
        nxt = acl @ e
        assert nxt @ term.p @ nxt - e @ term.p @ e <= -stage + 1e-9 * (e @ term.p @ e)


# ------------------------------------------------------------------------- Lemma 1


def _lemma1_reference(ts: float, epsilon: float) -> tuple[float, float, float, float]:
    """η1, η2, α (position rows) and α (whole state) from explicit 2x2 algebra on one axis.

    With A1 = [[1, T], [0, 1]] and B1 = [T²/2, T]ᵀ, [A1B1 B1] = [[3T²/2, T²/2], [T, T]]
    has determinant T³; every matrix of Lemma 1 is its one-axis version ⊗ I_m, and the
    2-norm of M ⊗ I_m is that of M.
    """
    t = ts
    ab_b = np.array([[1.5 * t * t, 0.5 * t * t], [t, t]])
    det = ab_b[0, 0] * ab_b[1, 1] - ab_b[0, 1] * ab_b[1, 0]
    inv = np.array([[ab_b[1, 1], -ab_b[0, 1]], [-ab_b[1, 0], ab_b[0, 0]]]) / det
    a1 = np.array([[1.0, t], [0.0, 1.0]])
    a2 = a1 @ a1
    row1 = inv[0] @ a2  # [I 0][AB B]⁻¹A², a 1x2 row per axis
    row2 = inv[1] @ a2  # [0 I][AB B]⁻¹A²
    eta1 = 2.0 * epsilon * math.hypot(*row1)
    eta2 = 2.0 * epsilon * math.hypot(*row2)
    b1 = np.array([0.5 * t * t, t])
    transition = (np.eye(2) - np.outer(b1, inv[0] @ a1)) @ a1  # (30)
    alpha_pos = 2.0 * epsilon * math.hypot(*transition[0])
    alpha_full = 2.0 * epsilon * np.linalg.svd(transition, compute_uv=False)[0]
    return eta1, eta2, alpha_pos, float(alpha_full)


def test_lemma1_at_the_papers_numbers() -> None:
    # ε = 0.1, T_s = 0.1: row 1 of [AB B]⁻¹A² is [1/T², 3/(2T)] = [100, 15],
    # row 2 is [-1/T², -1/(2T)] = [-100, -5].
    bounds = lemma1_bounds(DoubleIntegrator(2, 0.1), 0.1)
    assert bounds.eta1_mps2 == pytest.approx(0.2 * math.hypot(100.0, 15.0), rel=1e-12)
    assert bounds.eta2_mps2 == pytest.approx(0.2 * math.hypot(100.0, 5.0), rel=1e-12)
    assert bounds.eta1_mps2 == pytest.approx(20.2, abs=0.05)
    assert bounds.eta2_mps2 == pytest.approx(20.0, abs=0.05)
    assert bounds.alpha_m == pytest.approx(0.1, abs=0.001)
    assert bounds.alpha_full == pytest.approx(2.0, abs=0.01)


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize(("ts", "epsilon"), [(0.1, 0.1), (0.1, 1e-3), (0.5, 0.01), (1.0, 0.3)])
def test_lemma1_matches_one_axis_algebra(m: int, ts: float, epsilon: float) -> None:
    bounds = lemma1_bounds(DoubleIntegrator(m, ts), epsilon)
    eta1, eta2, alpha_pos, alpha_full = _lemma1_reference(ts, epsilon)
    assert bounds.eta1_mps2 == pytest.approx(eta1, rel=1e-9)
    assert bounds.eta2_mps2 == pytest.approx(eta2, rel=1e-9)
    assert bounds.alpha_m == pytest.approx(alpha_pos, rel=1e-9)
    assert bounds.alpha_full == pytest.approx(alpha_full, rel=1e-9)


def test_lemma1_is_linear_in_epsilon() -> None:
    model = DoubleIntegrator(2, 0.2)
    one = lemma1_bounds(model, 0.01)
    three = lemma1_bounds(model, 0.03)
    for name in ("eta1_mps2", "eta2_mps2", "alpha_m", "alpha_full"):
        assert getattr(three, name) == pytest.approx(3.0 * getattr(one, name), rel=1e-12)


def test_lemma1_two_step_correction_rejoins_the_plan() -> None:
    # (27)-(28): the corrections -[I 0]M ξ and -[0 I]M ξ with M = [AB B]⁻¹A² cancel a
    # state error ξ at k+1 after two steps; η1, η2 bound them for ||ξ|| <= 2ε.
    model = DoubleIntegrator(2, 0.1)
    a, b = model.a, model.b
    m_mat = np.linalg.inv(np.hstack([a @ b, b])) @ a @ a
    rng = np.random.default_rng(5)
    epsilon = 0.05
    bounds = lemma1_bounds(model, epsilon)
    for _ in range(20):
        xi = rng.normal(size=4)
        xi *= 2.0 * epsilon / np.linalg.norm(xi)
        du1, du2 = -m_mat[:2] @ xi, -m_mat[2:] @ xi
        np.testing.assert_allclose(a @ (a @ xi + b @ du1) + b @ du2, 0.0, atol=1e-12)
        assert np.linalg.norm(du1) <= bounds.eta1_mps2 * (1 + 1e-12)
        assert np.linalg.norm(du2) <= bounds.eta2_mps2 * (1 + 1e-12)


@pytest.mark.parametrize("horizon", [1, 2, 3, 15])
def test_input_bounds_follow_13(horizon: int) -> None:
    bounds = Lemma1Bounds(eta1_mps2=0.3, eta2_mps2=0.2, alpha_m=0.0, alpha_full=0.0)
    out = bounds.input_bounds(2.0, horizon)
    assert out.shape == (horizon,)
    expected = [2.0, 1.7] + [1.5] * (horizon - 2)
    np.testing.assert_allclose(out, expected[:horizon], rtol=0, atol=1e-15)


def test_feasible_for() -> None:
    # The paper's numbers: η1 + η2 ≈ 40 m/s² > ū = 2.
    assert not lemma1_bounds(DoubleIntegrator(2, 0.1), 0.1).feasible_for(2.0)
    # ε = 0.01 at T_s = 0.1 still leaves nothing: η1 + η2 ≈ 4.02.
    assert not lemma1_bounds(DoubleIntegrator(2, 0.1), 0.01).feasible_for(2.0)
    # ε = 1e-3 at T_s = 0.1: η1 + η2 ≈ 0.402 < 2.
    small = lemma1_bounds(DoubleIntegrator(2, 0.1), 1e-3)
    assert small.eta1_mps2 + small.eta2_mps2 == pytest.approx(0.402, abs=1e-3)
    assert small.feasible_for(2.0)
    assert not small.feasible_for(0.4)
    # T_s = 1, ε = 0.01: η1 + η2 ≈ 0.058.
    assert lemma1_bounds(DoubleIntegrator(3, 1.0), 0.01).feasible_for(2.0)


def test_admm_adjustments_by_tightening_mode() -> None:
    flock = FlockParams(sample_time_s=1.0, horizon=6, max_accel_mps2=2.0)
    lemma = lemma1_bounds(DoubleIntegrator(2, 1.0), 0.01)
    none, alpha_none = admm_adjustments(flock, AdmmParams(epsilon=0.01, tightening="none"))
    np.testing.assert_array_equal(none, np.full(6, 2.0))
    tight, alpha_tight = admm_adjustments(flock, AdmmParams(epsilon=0.01, tightening="lemma1"))
    np.testing.assert_allclose(tight, lemma.input_bounds(2.0, 6))
    # (14) relaxes the separation in both modes.
    assert alpha_none == alpha_tight == pytest.approx(lemma.alpha_m)


# ----------------------------------------------------------------------- Assumption 2


def test_assumption2_fails_at_the_papers_numbers() -> None:
    flock = FlockParams(r_comm_m=7.0, r_sep_m=5.0, max_speed_mps=3.0, horizon=15, sample_time_s=0.1)
    # 2(H+1)T_s v̄ + r_n = 2·16·0.1·3 + 5 = 14.6 m > 7 m.
    assert not assumption2_holds(flock)
    assert "14.6" in assumption2_message(flock)


def test_assumption2_holds_with_a_large_enough_range() -> None:
    def paper_with(r_comm_m: float) -> FlockParams:
        return FlockParams(
            r_comm_m=r_comm_m, r_sep_m=5.0, max_speed_mps=3.0, horizon=15, sample_time_s=0.1
        )

    assert assumption2_holds(paper_with(14.7))
    assert not assumption2_holds(paper_with(14.5))

    # Strict inequality, on exactly representable numbers: 2·2·0.5·1 + 1 = 3.
    def exact_with(r_comm_m: float) -> FlockParams:
        return FlockParams(
            r_comm_m=r_comm_m, r_sep_m=1.0, max_speed_mps=1.0, horizon=1, sample_time_s=0.5
        )

    assert not assumption2_holds(exact_with(3.0))
    assert assumption2_holds(exact_with(3.0001))
