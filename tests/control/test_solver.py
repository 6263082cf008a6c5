"""QpWorkspace: exact against a full solve, KKT conditions, warm in place = from scratch."""

from __future__ import annotations

import dataclasses
import gc
import itertools

import numpy as np
import pytest
import qpsolvers
from scipy.optimize import lsq_linear

from groundstation.control.model import DoubleIntegrator, stage_weights, terminal_design
from groundstation.control.params import FlockParams
from groundstation.control.problem import (
    ProblemData,
    ProblemStructure,
    QpMatrices,
    RowKind,
    build_qp,
    obstacle_predictions,
    reference_trajectory,
)
from groundstation.control.solver import Backend, QpSolution, QpWorkspace, SolveStatus, identity
from groundstation.errors import ModelError

BACKENDS: tuple[Backend, ...] = ("daqp", "proxsuite")
_R_SEP = 3.5

# A bug in the proxsuite backend, found by these tests (see the dedicated test below).
_PROXSUITE_FALSE_INFEASIBLE = (
    "bug: _ProxsuiteRestricted reports INFEASIBLE for a feasible QP. After an in-place "
    "update() with a grown working set, ProxQP warm-started with "
    "WARM_START_WITH_PREVIOUS_RESULT returns PROXQP_PRIMAL_INFEASIBLE within a few "
    "iterations (spurious infeasibility certificate); a cold solve of the same restricted "
    "QP succeeds (so does eps_primal_inf = 1e-12), and so do DAQP and qpsolvers' proxqp "
    "on the full QP"
)


def _structure(d: int, m: int, *, horizon: int = 8, all_pairs: bool = False) -> ProblemStructure:
    model = DoubleIntegrator(m, 0.1)
    q, r = stage_weights(FlockParams(dim=m))
    pairs = (
        tuple(itertools.combinations(range(d), 2))
        if all_pairs
        else tuple((0, b) for b in range(1, d))
    )
    return ProblemStructure(
        model=model,
        terminal=terminal_design(model, q, r),
        horizon=horizon,
        weights=(4.0,) + (1.0,) * (d - 1),
        rho=2.0,
        pairs=pairs,
        max_speed_mps=1.5,
        input_bounds_mps2=(2.0,) * horizon,
        r_sep_m=(_R_SEP,) * horizon,
        polygon_sides=8,
    )


def _data(st: ProblemStructure, seed: int) -> ProblemData:
    """Members on a circle of radius 3 around a reference that pulls them together, slow
    enough to stop in time (feasible), with one obstacle in the way of member 0."""
    d, h, m = st.members, st.horizon, st.model.dim
    rng = np.random.default_rng(seed)
    turn = rng.uniform(0.0, 2.0 * np.pi)
    angles = turn + 2.0 * np.pi * np.arange(d) / max(d, 3)
    q0 = np.zeros((d, m))
    q0[:, 0], q0[:, 1] = 3.0 * np.cos(angles), 3.0 * np.sin(angles)
    if m == 3:
        q0[:, 2] = rng.uniform(-0.3, 0.3, size=d)
    p0 = rng.uniform(-0.4, 0.4, size=(d, m))
    x0 = np.hstack([q0, p0])
    x_r = np.concatenate([rng.uniform(-0.5, 0.5, size=m), rng.uniform(-0.3, 0.3, size=m)])
    ref = reference_trajectory(st.model, x_r, h)
    t = st.model.sample_time_s * np.arange(1, h + 1)
    plan = q0[:, None, :] + t[None, :, None] * p0[:, None, :]
    z = np.concatenate([plan, np.broadcast_to(p0[:, None, :], (d, h, m))], axis=2)
    z = z + rng.normal(scale=0.2, size=z.shape)
    lam = rng.normal(scale=2.0, size=z.shape)
    obstacle = 0.55 * q0[0] + 0.1 * rng.normal(size=m)
    obs_pos, obs_r = obstacle_predictions([(obstacle, np.zeros(m), 1.0)], 0.1, h, m)
    return ProblemData(x0, ref, z, lam, plan, obs_pos, obs_r)


def _reference_solution(qp: QpMatrices) -> np.ndarray:
    """The full QP, every row, by qpsolvers' ProxQP interface."""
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
    assert u is not None, "reference solver failed on a feasible instance"
    return np.asarray(u)


def _solve(ws: QpWorkspace, qp: QpMatrices) -> QpSolution:
    """``ws.solve(qp)``; the known false infeasibility of proxsuite is reported as xfail.

    Only that exact symptom (INFEASIBLE on a QP the reference solver solves) is excused,
    and it has its own strict test; any wrong answer still fails.
    """
    sol = ws.solve(qp)
    if ws.backend == "proxsuite" and sol.status is SolveStatus.INFEASIBLE:
        _reference_solution(qp)  # asserts that the QP is feasible
        pytest.xfail(_PROXSUITE_FALSE_INFEASIBLE)
    return sol


def _kkt_residual(qp: QpMatrices, u: np.ndarray) -> float:
    """Smallest stationarity residual ||Hu + g + A_eqᵀy + C_actᵀz|| over y free, z >= 0.

    Only rows active at ``u`` get a multiplier, so complementary slackness and dual
    feasibility hold by construction; a small residual certifies optimality of ``u``.
    """
    slack = qp.c @ u - qp.c_upper
    active = slack > -1e-6
    ne, na = qp.a_eq.shape[0], int(active.sum())
    basis = np.hstack([qp.a_eq.T, qp.c[active].T])
    rhs = -(qp.h @ u + qp.g)
    lower = np.concatenate([np.full(ne, -np.inf), np.zeros(na)])
    fit = lsq_linear(basis, rhs, bounds=(lower, np.full(ne + na, np.inf)), tol=1e-12)
    scale = max(1.0, float(np.linalg.norm(qp.g)))
    return float(np.linalg.norm(basis @ fit.x - rhs)) / scale


def _objective(qp: QpMatrices, u: np.ndarray) -> float:
    return float(0.5 * u @ qp.h @ u + qp.g @ u)


_INSTANCES = [(d, m, seed) for d, m in [(1, 2), (2, 2), (3, 2), (3, 3)] for seed in range(3)]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(("d", "m", "seed"), _INSTANCES)
def test_workspace_solves_the_full_qp(backend: Backend, d: int, m: int, seed: int) -> None:
    st = _structure(d, m)
    qp = build_qp(st, _data(st, seed))
    sol = _solve(QpWorkspace(backend), qp)
    assert sol.status is SolveStatus.SOLVED and sol.solved
    assert sol.u is not None
    expected = _reference_solution(qp)
    np.testing.assert_allclose(sol.u, expected, rtol=0, atol=1e-5)
    # Primal feasibility of every row of the full QP, not only the working set.
    assert np.max(qp.c @ sol.u - qp.c_upper) <= 1e-6
    assert sol.max_violation <= 1e-6
    np.testing.assert_allclose(qp.a_eq @ sol.u, qp.b_eq, atol=1e-6)
    assert _kkt_residual(qp, sol.u) <= 1e-6
    assert _objective(qp, sol.u) == pytest.approx(_objective(qp, expected), rel=1e-6, abs=1e-6)
    # Constraint generation kept a strict subset of the rows.
    assert sol.working_rows < qp.c.shape[0]
    assert sol.rounds >= 1


def test_instances_have_active_coupling_rows() -> None:
    # The comparisons above are only meaningful if separation or obstacle rows bind.
    binding = 0
    for d, m, seed in _INSTANCES:
        st = _structure(d, m)
        qp = build_qp(st, _data(st, seed))
        u = _reference_solution(qp)
        slack = qp.c @ u - qp.c_upper
        coupled = (qp.row_kind == RowKind.SEPARATION) | (qp.row_kind == RowKind.OBSTACLE)
        binding += int(np.any(slack[coupled] > -1e-6))
    assert binding >= len(_INSTANCES) // 2


@pytest.mark.parametrize("seed", range(3))
def test_backends_agree_on_problem_1(seed: int) -> None:
    st = _structure(4, 2, all_pairs=True)
    qp = build_qp(st, _data(st, seed))
    u_daqp = QpWorkspace("daqp").solve(qp).u
    u_prox = _solve(QpWorkspace("proxsuite"), qp).u
    assert u_daqp is not None and u_prox is not None
    np.testing.assert_allclose(u_daqp, u_prox, rtol=0, atol=1e-5)
    np.testing.assert_allclose(u_daqp, _reference_solution(qp), rtol=0, atol=1e-5)


# ------------------------------------------------------------ warm, in place (habit 2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_updating_only_g_in_place_equals_fresh_workspaces(backend: Backend) -> None:
    # ADMM iterations: H and every row stay the same objects; only g changes.
    st = _structure(3, 2)
    data = _data(st, seed=5)
    base = build_qp(st, data)
    rng = np.random.default_rng(0)
    warm = QpWorkspace(backend)
    for _ in range(8):
        lam = data.lam + rng.normal(scale=3.0, size=data.lam.shape)
        z = data.z + rng.normal(scale=0.3, size=data.z.shape)
        g = build_qp(
            st,
            ProblemData(
                data.x0,
                data.reference,
                z,
                lam,
                data.plan_position_m,
                data.obstacle_position_m,
                data.obstacle_radius_m,
            ),
        ).g
        qp = QpMatrices(base.h, g, base.a_eq, base.b_eq, base.c, base.c_upper, base.row_kind)
        got = _solve(warm, qp)
        fresh = _solve(QpWorkspace(backend), qp)
        assert got.solved and fresh.solved
        assert got.u is not None and fresh.u is not None
        # Both are solver-accurate (ProxQP's eps_abs 1e-7 gives ~1e-6 in u).
        np.testing.assert_allclose(got.u, fresh.u, rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.u, _reference_solution(qp), rtol=0, atol=1e-5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_new_rows_every_instance_equal_fresh_workspaces(backend: Backend) -> None:
    # Control steps: new states, plans and rows each time; sizes change too.
    warm = QpWorkspace(backend)
    structures = {d: _structure(d, 2) for d in (2, 3)}
    for k, d in enumerate([2, 2, 3, 3, 2, 3]):
        qp = build_qp(structures[d], _data(structures[d], seed=20 + k))
        got = _solve(warm, qp)
        fresh = _solve(QpWorkspace(backend), qp)
        assert got.u is not None and fresh.u is not None
        np.testing.assert_allclose(got.u, fresh.u, rtol=0, atol=1e-6)


def test_daqp_identities_are_shared_and_bounded() -> None:
    # DAQP gets H = I of the restricted QP's size (variables plus the slacks of the soft
    # working rows), which changes from setup to setup. Workspaces used to keep one per
    # size for good: 100 vehicles held hundreds of MB after 50 steps.
    identity.cache_clear()
    sizes = set()
    for k, (d, h) in enumerate(itertools.product((1, 2, 3, 4), range(4, 17))):
        ws = QpWorkspace("daqp")
        st = _structure(d, 2, horizon=h)
        qp = build_qp(st, _data(st, seed=k))
        got = _solve(ws, qp)
        assert got.solved and got.u is not None
        np.testing.assert_allclose(got.u, _reference_solution(qp), rtol=0, atol=1e-5)
        sizes.add(qp.nv)
    info = identity.cache_info()
    assert len(sizes) > info.maxsize  # more sizes than the cache holds ...
    assert info.currsize == info.maxsize  # ... and it stayed at its bound
    assert info.hits > 0  # setups of the same size share one


@pytest.mark.parametrize("backend", BACKENDS)
def test_workspace_recovers_after_an_infeasible_instance(backend: Backend) -> None:
    st = _structure(2, 2)
    feasible = build_qp(st, _data(st, seed=0))
    ws = QpWorkspace(backend)
    first = _solve(ws, feasible)
    assert ws.solve(_infeasible_qp(st)).status is SolveStatus.INFEASIBLE
    again = _solve(ws, feasible)
    assert first.u is not None and again.u is not None
    np.testing.assert_allclose(again.u, first.u, rtol=0, atol=1e-6)


def test_proxsuite_workspace_does_not_call_a_feasible_qp_infeasible() -> None:
    wrong = []
    for (d, m), seed in itertools.product([(2, 2), (3, 2)], range(10)):
        st = _structure(d, m)
        qp = build_qp(st, _data(st, seed))
        u = _reference_solution(qp)  # feasible: the full QP has a solution ...
        assert np.max(qp.c @ u - qp.c_upper) <= 1e-7  # ... that satisfies every row
        sol = QpWorkspace("proxsuite").solve(qp)
        if sol.status is SolveStatus.INFEASIBLE:
            wrong.append((d, m, seed, sol.rounds))
    assert not wrong, f"feasible QPs reported infeasible (d, m, seed, rounds): {wrong}"


@pytest.mark.parametrize(
    "backend",
    [
        "daqp",
        "proxsuite",
    ],
)
def test_workspace_notices_a_new_hessian_of_the_same_shape(backend: Backend) -> None:
    st = _structure(1, 2)
    base = build_qp(st, _data(st, seed=3))

    def with_hessian(h: np.ndarray) -> QpMatrices:
        return QpMatrices(h, base.g, base.a_eq, base.b_eq, base.c, base.c_upper)

    ws = QpWorkspace(backend)
    first = with_hessian(np.array(base.h))
    assert ws.solve(first).solved
    stale_id = id(first.h)
    del first
    gc.collect()
    # A different Hessian; look (boundedly) for one that reuses the freed array's id,
    # keeping the misses alive so the allocator moves on.
    misses: list[np.ndarray] = []
    h_new = None
    for _ in range(2000):
        candidate = base.h * 3.0
        if id(candidate) == stale_id:
            h_new = candidate
            break
        misses.append(candidate)
    if h_new is None:
        if backend == "proxsuite":
            pytest.skip("the allocator did not reuse the freed Hessian's id")
        h_new = misses[0]
    qp = with_hessian(h_new)
    got = ws.solve(qp)
    fresh = QpWorkspace(backend).solve(qp)
    assert got.u is not None and fresh.u is not None
    np.testing.assert_allclose(got.u, fresh.u, rtol=0, atol=1e-6)


# -------------------------------------------------------- failures: values and errors


def _infeasible_qp(st: ProblemStructure) -> QpMatrices:
    """Members 0 and 1 at the same place at rest, 100 m apart one step later: impossible."""
    h, m = st.horizon, st.model.dim
    x0 = np.zeros((st.members, 2 * m))
    ref = reference_trajectory(st.model, np.zeros(2 * m), h)
    z = np.zeros((st.members, h, 2 * m))
    plan = np.zeros((st.members, h, m))
    plan[1, :, 0] = 1.0  # a direction to separate along
    obs_pos, obs_r = obstacle_predictions([], st.model.sample_time_s, h, m)
    far = ProblemStructure(
        model=st.model,
        terminal=st.terminal,
        horizon=h,
        weights=st.weights,
        rho=st.rho,
        pairs=st.pairs,
        max_speed_mps=st.max_speed_mps,
        input_bounds_mps2=st.input_bounds_mps2,
        r_sep_m=(100.0,) * h,
        polygon_sides=st.polygon_sides,
    )
    return build_qp(far, ProblemData(x0, ref, z, z, plan, obs_pos, obs_r))


@pytest.mark.parametrize("backend", BACKENDS)
def test_infeasible_qp_is_a_result_not_an_exception(backend: Backend) -> None:
    qp = _infeasible_qp(_structure(2, 2))
    sol = QpWorkspace(backend).solve(qp)
    assert sol.status is SolveStatus.INFEASIBLE
    assert not sol.solved
    assert sol.u is None
    assert sol.max_violation == float("inf")
    # The reference solver agrees that there is no solution.
    assert (
        qpsolvers.solve_qp(
            qp.h, qp.g, qp.c, qp.c_upper, qp.a_eq, qp.b_eq, solver="proxqp", eps_abs=1e-9
        )
        is None
    )


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("field", ["g", "c_upper"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_vectors_raise_model_error(backend: Backend, field: str, bad: float) -> None:
    st = _structure(2, 2)
    qp = build_qp(st, _data(st, seed=0))
    vec = np.array(getattr(qp, field))
    vec[3] = bad
    fields = {
        "h": qp.h,
        "g": qp.g,
        "a_eq": qp.a_eq,
        "b_eq": qp.b_eq,
        "c": qp.c,
        "c_upper": qp.c_upper,
    }
    fields[field] = vec
    with pytest.raises(ModelError):
        QpWorkspace(backend).solve(QpMatrices(**fields, row_kind=qp.row_kind))


def test_nan_in_equality_rhs_raises_model_error() -> None:
    st = _structure(2, 2)
    qp = build_qp(st, _data(st, seed=0))
    bad = QpMatrices(qp.h, qp.g, qp.a_eq, np.full_like(qp.b_eq, np.nan), qp.c, qp.c_upper)
    with pytest.raises(ModelError):
        QpWorkspace("daqp").solve(bad)


def _soft_rows(qp: QpMatrices) -> np.ndarray:
    return np.isin(qp.row_kind, (RowKind.SEPARATION, RowKind.OBSTACLE, RowKind.VELOCITY))


def test_soft_rows_of_a_feasible_qp_hold_exactly() -> None:
    st = _structure(2, 2)
    for seed in range(3):
        qp = build_qp(st, _data(st, seed))
        soft = dataclasses.replace(qp, soft=_soft_rows(qp))
        sol = QpWorkspace().solve(soft)
        assert sol.solved and sol.u is not None
        # Exact penalty: where the hard QP is feasible, its minimiser comes back.
        np.testing.assert_allclose(sol.u, _reference_solution(qp), rtol=0, atol=1e-4)
        assert np.max(qp.c @ sol.u - qp.c_upper) <= 1e-5


def test_soft_rows_of_an_infeasible_qp_give_way_and_the_hard_rows_hold() -> None:
    qp = _infeasible_qp(_structure(2, 2))
    assert not QpWorkspace().solve(qp).solved
    mask = _soft_rows(qp)
    sol = QpWorkspace().solve(dataclasses.replace(qp, soft=mask))
    assert sol.solved and sol.u is not None
    slack = qp.c @ sol.u - qp.c_upper
    assert np.max(slack[~mask]) <= 1e-5  # input bounds hold
    np.testing.assert_allclose(qp.a_eq @ sol.u, qp.b_eq, atol=1e-5)  # so does (7f)
    assert np.max(slack[mask]) > 1.0  # the 100 m separation cannot be met


def test_unknown_backend_is_a_model_error() -> None:
    with pytest.raises(ModelError):
        QpWorkspace("osqp")  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["experiment", "paper"])
def test_the_flock_working_set_margins_change_the_time_not_the_solution(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Margins on the scale of r_n pick the first working set; the rows it misses are
    added until none is violated, so the inputs are those of a full working set."""
    from groundstation.control import solver
    from groundstation.control.dmpc import DmpcController
    from sim.runner import run_scenario
    from sim.scenario import load_builtin

    scenario = load_builtin(name)
    n = scenario.initial_state.n

    def inputs() -> np.ndarray:
        ctrl = DmpcController(scenario.flock, scenario.admm, n)
        run = run_scenario(scenario, ctrl, steps=25)
        return np.array([r.input_mps2 for r in run.records])

    scaled = inputs()
    margins = solver.flock_workspace("daqp", scenario.flock.r_sep_m)
    assert margins._keep_slack == pytest.approx(0.12 * scenario.flock.r_sep_m)
    monkeypatch.setattr(solver, "KEEP_SLACK_PER_R_SEP", 1e9)  # every row from the start
    every_row = inputs()
    np.testing.assert_allclose(scaled, every_row, atol=1e-8)


def test_a_seeded_active_set_gives_the_same_solution_in_fewer_iterations() -> None:
    st = _structure(3, 2)
    for seed in range(3):
        qp = build_qp(st, _data(st, seed), compact=True)
        cold = QpWorkspace()
        first = cold.solve(qp)
        active = cold.active_rows()
        assert first.solved and active is not None and active.size > 0
        seeded = QpWorkspace().solve(qp, active=active)
        assert seeded.solved and seeded.u is not None and first.u is not None
        np.testing.assert_allclose(seeded.u, first.u, atol=1e-8)
        assert seeded.iterations < first.iterations
        # A wrong seed costs iterations, never the solution.
        wrong = QpWorkspace().solve(qp, active=np.arange(0, qp.c.shape[0], 7))
        assert wrong.solved and wrong.u is not None
        np.testing.assert_allclose(wrong.u, first.u, atol=1e-6)


def test_the_local_controllers_seed_each_first_solve_and_apply_the_same_inputs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from groundstation.control import admm
    from groundstation.control.dmpc import DmpcController
    from sim.runner import run_scenario
    from sim.scenario import load_builtin, with_overrides

    scenario = with_overrides(load_builtin("paper"), rho=50.0)
    n = scenario.initial_state.n

    def run() -> tuple[np.ndarray, int]:
        ctrl = DmpcController(scenario.flock, scenario.admm, n)
        iterations = 0
        original = QpWorkspace.solve

        def counting(self: QpWorkspace, qp: QpMatrices, **kw: object) -> QpSolution:
            nonlocal iterations
            sol = original(self, qp, **kw)  # type: ignore[arg-type]
            iterations += sol.iterations
            return sol

        monkeypatch.setattr(QpWorkspace, "solve", counting)
        records = run_scenario(scenario, ctrl, steps=60).records
        monkeypatch.undo()
        return np.array([r.input_mps2 for r in records]), iterations

    seeded, with_seed = run()
    monkeypatch.setattr(admm.LocalController, "_previous_active", lambda self, ws: None)
    cold, without = run()
    np.testing.assert_allclose(seeded, cold, atol=1e-7)
    assert with_seed < 0.9 * without  # 0.86 over these 60 forming steps; fewer once formed
