"""The pure QP builder against the paper's cost (10) and constraints (6), (7d)-(7f), (16).

Every test here inspects plain matrices; a solver is used only to get a solution to
check the constraints on.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import qpsolvers

from groundstation.control.admm import LocalController
from groundstation.control.model import (
    DoubleIntegrator,
    admm_adjustments,
    stage_weights,
    terminal_design,
)
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.problem import (
    ProblemData,
    ProblemStructure,
    QpMatrices,
    RowKind,
    build_qp,
    obstacle_predictions,
    predict_states,
    reference_trajectory,
)

_FLOCK = FlockParams(dim=2, sample_time_s=0.1, horizon=6, max_speed_mps=3.0, max_accel_mps2=2.0)


def _structure(
    d: int,
    m: int,
    *,
    horizon: int = 6,
    rho: float = 2.0,
    pairs: tuple[tuple[int, int], ...] | None = None,
    r_sep_m: float = 4.0,
    n_vehicles: int = 5,
    sides: int = 8,
    split: bool = False,
) -> ProblemStructure:
    model = DoubleIntegrator(m, 0.1)
    q, r = stage_weights(FlockParams(dim=m, q_position=1.5, q_velocity=0.5, r_input=0.2))
    # Decreasing per-step input bounds as (13) would give, and a relaxed first step (14).
    bounds = tuple(2.0 - 0.1 * min(s, 2) for s in range(horizon))
    r_sep = (r_sep_m - 0.3,) + (r_sep_m,) * (horizon - 1)
    return ProblemStructure(
        model=model,
        terminal=terminal_design(model, q, r),
        horizon=horizon,
        weights=(float(n_vehicles - 1),) + (1.0,) * (d - 1),
        rho=rho,
        pairs=tuple((0, b) for b in range(1, d)) if pairs is None else pairs,
        max_speed_mps=3.0,
        input_bounds_mps2=bounds,
        r_sep_m=r_sep,
        polygon_sides=sides,
        split_separation=split,
    )


def _data(st: ProblemStructure, *, n_obs: int = 1, seed: int = 0) -> ProblemData:
    d, h, m = st.members, st.horizon, st.model.dim
    rng = np.random.default_rng(seed)
    x0 = np.hstack([rng.uniform(-8.0, 8.0, size=(d, m)), rng.uniform(-1.0, 1.0, size=(d, m))])
    x_r = np.concatenate([rng.normal(size=m), rng.uniform(-1.0, 1.0, size=m)])
    ref = reference_trajectory(st.model, x_r, h)
    z = rng.normal(size=(d, h, 2 * m))
    z[:, :, :m] += x0[:, None, :m]
    lam = rng.normal(size=(d, h, 2 * m))
    plan = x0[:, None, :m] + rng.normal(scale=0.5, size=(d, h, m))
    obstacles = [
        (rng.uniform(-10.0, 10.0, size=m), rng.uniform(-0.5, 0.5, size=m), 3.0)
        for _ in range(n_obs)
    ]
    obs_pos, obs_r = obstacle_predictions(obstacles, st.model.sample_time_s, h, m)
    return ProblemData(x0, ref, z, lam, plan, obs_pos, obs_r)


def _kind_slack(qp: QpMatrices, u: np.ndarray, kind: RowKind) -> np.ndarray:
    rows = qp.row_kind == kind
    return qp.c[rows] @ u - qp.c_upper[rows]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


_CASES = [(1, 2), (1, 3), (3, 2), (3, 3)]


# ---------------------------------------------------------------------------- Hessian


@pytest.mark.parametrize(("d", "m"), _CASES)
@pytest.mark.parametrize("rho", [0.0, 2.0])
def test_hessian_is_symmetric_positive_definite(d: int, m: int, rho: float) -> None:
    st = _structure(d, m, rho=rho)
    qp = build_qp(st, _data(st))
    assert qp.h.shape == (d * st.horizon * m,) * 2
    np.testing.assert_array_equal(qp.h, qp.h.T)
    assert np.min(np.linalg.eigvalsh(qp.h)) > 0.0
    # Members do not share cost terms: H is block diagonal.
    nu = st.nu
    for a, b in itertools.permutations(range(d), 2):
        assert not np.any(qp.h[a * nu : (a + 1) * nu, b * nu : (b + 1) * nu])


# ------------------------------------------------------------------------ row counts


@pytest.mark.parametrize(("d", "m"), _CASES)
@pytest.mark.parametrize("n_obs", [0, 2])
@pytest.mark.parametrize("split", [False, True])
def test_row_counts_match_the_papers_index_ranges(d: int, m: int, n_obs: int, split: bool) -> None:
    st = _structure(d, m, split=split)
    qp = build_qp(st, _data(st, n_obs=n_obs))
    h = st.horizon
    k = st.polytope.normals.shape[0]
    counts = {kind: int(np.sum(qp.row_kind == kind)) for kind in RowKind}
    assert counts[RowKind.VELOCITY] == d * (h - 1) * k  # (7d), t = 1..H-1
    assert counts[RowKind.INPUT] == d * (h - 1) * k  # (7e), u(0..H-2); u(H-1) is κ
    # (6), t = 1..H, pairs (i, j); split: one half-space per vehicle of the pair.
    assert counts[RowKind.SEPARATION] == (2 if split else 1) * h * (d - 1)
    assert counts[RowKind.OBSTACLE] == h * n_obs * d  # (16), t = 1..H
    assert qp.c.shape == (sum(counts.values()), st.nv)
    assert qp.c_upper.shape == (qp.c.shape[0],)
    assert qp.a_eq.shape == (d * m, st.nv)  # (7f): one m-vector per member


def test_all_pairs_give_separation_rows_for_problem_1() -> None:
    st = _structure(4, 2, rho=0.0, pairs=tuple(itertools.combinations(range(4), 2)))
    qp = build_qp(st, _data(st, n_obs=0))
    assert int(np.sum(qp.row_kind == RowKind.SEPARATION)) == 6 * st.horizon


# ------------------------------------------------------------------- row semantics


@pytest.mark.parametrize(("d", "m"), _CASES)
def test_velocity_and_input_rows_are_the_polygons(d: int, m: int) -> None:
    st = _structure(d, m)
    data = _data(st, seed=d + m)
    qp = build_qp(st, data)
    poly = st.polytope
    rng = np.random.default_rng(1)
    for _ in range(3):
        u = rng.normal(scale=3.0, size=st.nv)
        x = predict_states(st, data.x0, u)
        uu = u.reshape(d, st.horizon, m)
        # (7d): C_k p(t) <= offset·v̄ for t = 1..H-1.
        vel = np.concatenate(
            [
                poly.normals @ x[a, t, m:] - poly.offset * st.max_speed_mps
                for a in range(d)
                for t in range(st.horizon - 1)
            ]
        )
        np.testing.assert_allclose(
            np.sort(_kind_slack(qp, u, RowKind.VELOCITY)), np.sort(vel), atol=1e-9
        )
        # (7e)/(13): C_k u(s) <= offset·ū(s) for s = 0..H-2.
        inp = np.concatenate(
            [
                poly.normals @ uu[a, s] - poly.offset * st.input_bounds_mps2[s]
                for a in range(d)
                for s in range(st.horizon - 1)
            ]
        )
        np.testing.assert_allclose(
            np.sort(_kind_slack(qp, u, RowKind.INPUT)), np.sort(inp), atol=1e-9
        )


@pytest.mark.parametrize(("d", "m"), _CASES)
def test_equality_rows_are_the_terminal_controller(d: int, m: int) -> None:
    st = _structure(d, m)
    data = _data(st, seed=7)
    qp = build_qp(st, data)
    k, g, h = st.terminal.k, st.terminal.g, st.horizon
    rng = np.random.default_rng(2)
    for _ in range(3):
        u = rng.normal(size=st.nv)
        x = predict_states(st, data.x0, u)
        uu = u.reshape(d, h, m)
        # (7f): u(H-1) - K x(H-1) - G x_r(H-1); x[:, t-1] is x(t).
        expected = np.concatenate(
            [uu[a, h - 1] - k @ x[a, h - 2] - g @ data.reference[h - 1] for a in range(d)]
        )
        np.testing.assert_allclose(qp.a_eq @ u - qp.b_eq, expected, atol=1e-9)


@pytest.mark.parametrize(("d", "m"), [(2, 2), (3, 2), (3, 3)])
def test_separation_rows_are_half_spaces_about_the_plans(d: int, m: int) -> None:
    st = _structure(d, m)
    data = _data(st, seed=3)
    qp = build_qp(st, data)
    rng = np.random.default_rng(3)
    for _ in range(3):
        u = rng.normal(scale=3.0, size=st.nv)
        q = predict_states(st, data.x0, u)[:, :, :m]
        expected = []
        for a, b in st.pairs:
            for t in range(st.horizon):
                eta = _unit(data.plan_position_m[a, t] - data.plan_position_m[b, t])
                expected.append(st.r_sep_m[t] - eta @ (q[a, t] - q[b, t]))
        slack = _kind_slack(qp, u, RowKind.SEPARATION)
        np.testing.assert_allclose(np.sort(slack), np.sort(expected), atol=1e-9)
        # Inner approximation: a satisfied row is a satisfied distance (Cauchy-Schwarz).
        rows = iter(slack)
        for a, b in st.pairs:
            for t in range(st.horizon):
                if next(rows) <= 0.0:
                    assert np.linalg.norm(q[a, t] - q[b, t]) >= st.r_sep_m[t] - 1e-9


@pytest.mark.parametrize(("d", "m"), [(2, 2), (3, 2), (3, 3)])
def test_split_separation_rows_are_two_half_spaces_at_the_midpoint(d: int, m: int) -> None:
    st = _structure(d, m, split=True)
    data = _data(st, seed=6)
    qp = build_qp(st, data)
    rng = np.random.default_rng(6)
    for _ in range(3):
        u = rng.normal(scale=3.0, size=st.nv)
        q = predict_states(st, data.x0, u)[:, :, :m]
        expected: list[float] = []
        pair_slacks = []
        for a, b in st.pairs:
            own: list[float] = []
            other: list[float] = []
            for t in range(st.horizon):
                pa, pb = data.plan_position_m[a, t], data.plan_position_m[b, t]
                eta, mid = _unit(pa - pb), 0.5 * (pa + pb)
                own.append(0.5 * st.r_sep_m[t] - eta @ (q[a, t] - mid))  # ηᵀ(q_a - c) >= r/2
                other.append(0.5 * st.r_sep_m[t] + eta @ (q[b, t] - mid))  # ηᵀ(q_b - c) <= -r/2
            expected += own + other
            pair_slacks.append((a, b, np.array(own), np.array(other)))
        slack = _kind_slack(qp, u, RowKind.SEPARATION)
        np.testing.assert_allclose(np.sort(slack), np.sort(expected), atol=1e-9)
        # Both halves satisfied imply (6) itself.
        for a, b, own_slack, other_slack in pair_slacks:
            both = (own_slack <= 0.0) & (other_slack <= 0.0)
            dist = np.linalg.norm(q[a] - q[b], axis=1)
            assert np.all(dist[both] >= np.array(st.r_sep_m)[both] - 1e-9)


@pytest.mark.parametrize(("d", "m"), [(1, 2), (3, 3)])
def test_obstacle_rows_are_half_spaces_about_the_plans(d: int, m: int) -> None:
    st = _structure(d, m)
    data = _data(st, n_obs=2, seed=4)
    qp = build_qp(st, data)
    u = np.random.default_rng(4).normal(scale=3.0, size=st.nv)
    q = predict_states(st, data.x0, u)[:, :, :m]
    expected = []
    for o in range(2):
        for a in range(d):
            for t in range(st.horizon):
                q_o = data.obstacle_position_m[o, t]
                eta = _unit(data.plan_position_m[a, t] - q_o)
                expected.append(data.obstacle_radius_m[o] - eta @ (q[a, t] - q_o))
    slack = _kind_slack(qp, u, RowKind.OBSTACLE)
    np.testing.assert_allclose(np.sort(slack), np.sort(expected), atol=1e-9)


def test_obstacle_predictions_move_at_constant_velocity() -> None:
    pos, radii = obstacle_predictions(
        [(np.array([1.0, 2.0]), np.array([0.5, -1.0]), 3.0)], 0.1, 4, 2
    )
    assert pos.shape == (1, 4, 2)
    np.testing.assert_allclose(pos[0, 3], [1.0 + 0.4 * 0.5, 2.0 - 0.4], atol=1e-15)
    np.testing.assert_array_equal(radii, [3.0])
    empty, no_radii = obstacle_predictions([], 0.1, 4, 3)
    assert empty.shape == (0, 4, 3) and no_radii.shape == (0,)


def test_reference_trajectory_follows_a() -> None:
    model = DoubleIntegrator(2, 0.1)
    ref = reference_trajectory(model, np.array([0.0, 0.0, 1.0, 1.0]), 15)
    assert ref.shape == (16, 4)
    np.testing.assert_allclose(ref[15], [1.5, 1.5, 1.0, 1.0], atol=1e-12)


# ------------------------------------------------------------- solved-QP constraints


def _solve_full(qp: QpMatrices) -> np.ndarray:
    u = qpsolvers.solve_qp(
        qp.h,
        qp.g,
        qp.c,
        qp.c_upper,
        qp.a_eq,
        qp.b_eq,
        solver="proxqp",
        eps_abs=1e-10,
        eps_rel=0.0,
    )
    assert u is not None
    return np.asarray(u)


def _conflict_case(split: bool = False) -> tuple[ProblemStructure, ProblemData]:
    """Two vehicles heading for the same reference point from either side, and an obstacle
    on vehicle 0's way: the linearised separation and obstacle rows must be active."""
    st = _structure(2, 2, horizon=10, r_sep_m=4.0, n_vehicles=2, split=split)
    x0 = np.array([[-3.0, 0.2, 1.0, 0.0], [3.0, -0.2, -1.0, 0.0]])
    ref = reference_trajectory(st.model, np.array([0.0, 0.0, 0.0, 0.0]), st.horizon)
    t = st.model.sample_time_s * np.arange(1, st.horizon + 1)
    # Linearise about the free motion, as a warm plan would.
    plan = x0[:, None, :2] + t[None, :, None] * x0[:, None, 2:]
    obs_pos, obs_r = obstacle_predictions(
        [(np.array([-1.5, -1.6]), np.zeros(2), 2.0)], st.model.sample_time_s, st.horizon, 2
    )
    z = np.zeros((2, st.horizon, 4))
    data = ProblemData(x0, ref, z, np.zeros_like(z), plan, obs_pos, obs_r)
    return st, data


@pytest.mark.parametrize("split", [False, True])
def test_solution_satisfies_the_true_nonconvex_constraints(split: bool) -> None:
    st, data = _conflict_case(split)
    qp = build_qp(st, data)
    u = _solve_full(qp)
    assert np.max(qp.c @ u - qp.c_upper) <= 1e-7
    x = predict_states(st, data.x0, u)
    q = x[:, :, :2]
    # Not vacuous: the separation and obstacle rows bind somewhere.
    assert np.max(_kind_slack(qp, u, RowKind.SEPARATION)) > -1e-6
    assert np.max(_kind_slack(qp, u, RowKind.OBSTACLE)) > -1e-6
    dist = np.linalg.norm(q[0] - q[1], axis=1)
    assert np.all(dist >= np.array(st.r_sep_m) - 1e-6)  # (6) itself, not its linearisation
    for a in range(2):
        clearance = np.linalg.norm(q[a] - data.obstacle_position_m[0], axis=1)
        assert np.all(clearance >= data.obstacle_radius_m[0] - 1e-6)  # (16) itself
    # (7d)/(7e) imply the true 2-norm bounds.
    uu = u.reshape(2, st.horizon, 2)
    assert np.all(np.linalg.norm(x[:, : st.horizon - 1, 2:], axis=2) <= st.max_speed_mps + 1e-7)
    bounds = np.array(st.input_bounds_mps2[: st.horizon - 1])
    assert np.all(np.linalg.norm(uu[:, : st.horizon - 1], axis=2) <= bounds + 1e-7)
    # (7f) at the solution.
    k, g, h = st.terminal.k, st.terminal.g, st.horizon
    for a in range(2):
        np.testing.assert_allclose(
            uu[a, h - 1], k @ x[a, h - 2] + g @ data.reference[h - 1], atol=1e-7
        )


# ---------------------------------------------------------------------- cost (10)


def _augmented_cost(st: ProblemStructure, data: ProblemData, u: np.ndarray) -> float:
    """J̄_i of (10) with J_i of (9), term by term from the predicted states."""
    d, h, m = st.members, st.horizon, st.model.dim
    x = predict_states(st, data.x0, u)
    uu = u.reshape(d, h, m)
    q, r, p = st.terminal.q, st.terminal.r, st.terminal.p
    total = 0.0
    for a, w in enumerate(st.weights):
        j = 0.0
        for t in range(1, h):  # t = 1..H-1: ||x(t) - x_r(t)||²_Q + ||u(t-1)||²_R
            e = x[a, t - 1] - data.reference[t]
            j += e @ q @ e + uu[a, t - 1] @ r @ uu[a, t - 1]
        e = x[a, h - 1] - data.reference[h]
        j += e @ p @ e  # terminal ||x(H) - x_r(H)||²_P
        total += w * j  # L_i ⊗ Q, L_i ⊗ R, L_i ⊗ P
        if st.rho > 0.0:
            for t in range(h):  # t = 1..H
                dev = x[a, t] - data.z[a, t]
                total += data.lam[a, t] @ dev + 0.5 * st.rho * dev @ dev
    return float(total)


@pytest.mark.parametrize(("d", "m"), _CASES)
@pytest.mark.parametrize("rho", [0.0, 2.0])
def test_qp_objective_is_the_augmented_cost(d: int, m: int, rho: float) -> None:
    st = _structure(d, m, rho=rho)
    data = _data(st, seed=11)
    qp = build_qp(st, data)
    rng = np.random.default_rng(5)

    def objective(u: np.ndarray) -> float:
        return float(0.5 * u @ qp.h @ u + qp.g @ u)

    for _ in range(4):
        u1, u2 = rng.normal(size=(2, st.nv))
        lhs = objective(u1) - objective(u2)
        rhs = _augmented_cost(st, data, u1) - _augmented_cost(st, data, u2)
        assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-9)


def test_multipliers_and_consensus_plans_are_ignored_without_penalty() -> None:
    st = _structure(3, 2, rho=0.0)
    data = _data(st, seed=12)
    other = ProblemData(
        data.x0,
        data.reference,
        data.z + 5.0,
        data.lam - 3.0,
        data.plan_position_m,
        data.obstacle_position_m,
        data.obstacle_radius_m,
    )
    np.testing.assert_array_equal(build_qp(st, data).g, build_qp(st, other).g)


# --------------------------------------------------------- structure of P_i in admm.py


def test_local_controller_structure_is_problem_2() -> None:
    flock = FlockParams(dim=2, horizon=8, r_sep_m=5.0, sample_time_s=0.1)
    admm = AdmmParams(rho=3.0, epsilon=0.1)
    model = DoubleIntegrator(2, 0.1)
    q, r = stage_weights(flock)
    bounds, alpha = admm_adjustments(flock, admm)
    ctrl = LocalController(2, 6, flock, admm, terminal_design(model, q, r), bounds, alpha)
    st = ctrl.structure(3)
    assert st.weights == (5.0, 1.0, 1.0)  # L_i = diag(n-1, 1, ..., 1)
    assert st.pairs == ((0, 1), (0, 2))  # i against each neighbour
    assert st.rho == 3.0
    assert st.r_sep_m[0] == pytest.approx(5.0 - alpha)  # (14)
    assert st.r_sep_m[1:] == (5.0,) * 7
    assert st.split_separation == (admm.separation == "split")
    assert st.own_half == (admm.separation == "coupled+own")
    assert ctrl.structure(3) is st  # cached per neighbourhood size
