"""The fast paths equal the straightforward ones they replace.

Cached structure matrices, the vectorised row builder, compact rows (BlockRows), the
solver's least-distance form with its transformed-row cache, and the scalar warm plan
are each checked against a slow reference written the obvious way (loops, dense
matrices, a fresh build), so a cache that goes stale or a vectorisation slip fails here.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from groundstation.control.admm import LocalController, StateAnnouncement, brake_input
from groundstation.control.model import (
    DoubleIntegrator,
    admm_adjustments,
    stage_weights,
    terminal_design,
)
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.problem import (
    BlockRows,
    ProblemData,
    ProblemStructure,
    RowKind,
    build_qp,
    equality_rows,
    inequality_blocks,
    inequality_rows,
    linear_term_base,
    obstacle_predictions,
    predict_states,
    reference_trajectory,
)
from groundstation.control.solver import LdpFactor, QpWorkspace, block_size
from groundstation.errors import ModelError
from tests.control import test_solver as solver_cases

_MODES = ("coupled", "split", "coupled+own")


def _structure(
    d: int, m: int, *, mode: str = "coupled", relax: int = 1, horizon: int = 6
) -> ProblemStructure:
    model = DoubleIntegrator(m, 0.1)
    q, r = stage_weights(FlockParams(dim=m, q_position=1.5, q_velocity=0.5, r_input=0.2))
    return ProblemStructure(
        model=model,
        terminal=terminal_design(model, q, r),
        horizon=horizon,
        weights=(4.0,) + (1.0,) * (d - 1),
        rho=3.0,
        pairs=tuple((0, b) for b in range(1, d)),
        max_speed_mps=2.0,
        input_bounds_mps2=tuple(2.0 - 0.1 * min(s, 2) for s in range(horizon)),
        r_sep_m=(3.7,) + (4.0,) * (horizon - 1),
        polygon_sides=8,
        split_separation=mode == "split",
        own_half=mode == "coupled+own",
        relax_from_step=relax,
    )


def _data(st: ProblemStructure, *, n_obs: int, seed: int) -> ProblemData:
    """Members a few metres apart with plans near them, so that some plans fall short
    of the required distances (soft rows) and one pair of plans coincides at t = 3
    (the fallback direction)."""
    d, h, m = st.members, st.horizon, st.model.dim
    rng = np.random.default_rng(seed)
    x0 = np.hstack([rng.uniform(-4.0, 4.0, (d, m)), rng.uniform(-1.0, 1.0, (d, m))])
    ref = reference_trajectory(st.model, rng.normal(size=2 * m), h)
    z = rng.normal(size=(d, h, 2 * m))
    lam = rng.normal(size=(d, h, 2 * m))
    plan = x0[:, None, :m] + rng.normal(scale=0.5, size=(d, h, m))
    if d > 1:
        plan[1, 2] = plan[0, 2]
    obstacles = [(rng.uniform(-5.0, 5.0, m), rng.uniform(-0.5, 0.5, m), 3.0) for _ in range(n_obs)]
    obs_pos, obs_r = obstacle_predictions(obstacles, st.model.sample_time_s, h, m)
    return ProblemData(x0, ref, z, lam, plan, obs_pos, obs_r)


def _feasible_data(st: ProblemStructure, *, n_obs: int, seed: int) -> ProblemData:
    """Plans that some admissible inputs really fly, so every row is relaxed to a
    feasible bound where the plan falls short: a QP with a solution."""
    d, h, m = st.members, st.horizon, st.model.dim
    rng = np.random.default_rng(seed)
    x0 = np.hstack([rng.uniform(-3.0, 3.0, (d, m)), rng.uniform(-0.8, 0.8, (d, m))])
    ref = reference_trajectory(st.model, rng.normal(size=2 * m), h)
    inputs = rng.uniform(-0.35, 0.35, (d, h, m))
    a_eq, b_eq = equality_rows(st, ProblemData(x0, ref, *(np.zeros(0),) * 5))
    for a in range(d):  # (7f) fixes u(H-1); its row has I on u(H-1)
        rows = a_eq[a * m : (a + 1) * m, a * st.nu : (a + 1) * st.nu]
        inputs[a, -1] = 0.0
        inputs[a, -1] = b_eq[a * m : (a + 1) * m] - rows @ inputs[a].reshape(-1)
    plan = predict_states(st, x0, inputs.reshape(-1))[:, :, :m]
    obstacles = [(rng.uniform(-4.0, 4.0, m), rng.uniform(-0.3, 0.3, m), 2.5) for _ in range(n_obs)]
    obs_pos, obs_r = obstacle_predictions(obstacles, st.model.sample_time_s, h, m)
    z = rng.normal(size=(d, h, 2 * m))
    return ProblemData(x0, ref, z, rng.normal(size=z.shape), plan, obs_pos, obs_r)


# ------------------------------------------------------- slow reference builders


def _unit(diff: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    out = np.empty_like(diff)
    for t in range(diff.shape[0]):
        for v in (diff[t], fallback[t]):
            if np.linalg.norm(v) > 1e-9:
                out[t] = v / np.linalg.norm(v)
                break
        else:
            out[t] = np.eye(diff.shape[1])[0]
    return out


def _reference_rows(
    st: ProblemStructure, data: ProblemData
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(C, c_upper, kind, soft) row by row, as the paper writes (6), (7d), (7e), (16)."""
    h, m, d, nu = st.horizon, st.model.dim, st.members, st.nu
    phi, gamma = st.condensed
    poly = st.polytope
    rows: list[np.ndarray] = []
    upper: list[float] = []
    kind: list[int] = []
    soft: list[bool] = []

    def position_row(a: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        """q_a(t) = free + S U: (S (m, nv), free (m,)) for t = 1..H."""
        s = np.zeros((m, st.nv))
        s[:, a * nu : (a + 1) * nu] = gamma[(t - 1) * 2 * m : (t - 1) * 2 * m + m]
        return s, phi[(t - 1) * 2 * m : (t - 1) * 2 * m + m] @ data.x0[a]

    def add(coeff: np.ndarray, const: float, r: float, achieved: float, t: int, k: RowKind):
        # coeff U + const >= r, relaxed to what the plan achieves where it falls short.
        r_hard = r
        if t >= st.relax_from_step and achieved < r - 1e-6:
            r_hard = achieved - 1e-3
        rows.append(-coeff)
        upper.append(const - r_hard)
        kind.append(k)
        soft.append(False)
        if r_hard < r - 1e-12:
            rows.append(-coeff)
            upper.append(const - r)
            kind.append(k)
            soft.append(True)

    for a in range(d):
        for t in range(1, h):  # (7d), t = 1..H-1
            s = np.zeros((m, st.nv))
            s[:, a * nu : (a + 1) * nu] = gamma[(t - 1) * 2 * m + m : t * 2 * m]
            free = phi[(t - 1) * 2 * m + m : t * 2 * m] @ data.x0[a]
            for n_k in poly.normals:
                rows.append(n_k @ s)
                upper.append(poly.offset * st.max_speed_mps - n_k @ free)
                kind.append(RowKind.VELOCITY)
                soft.append(False)
        for s_ in range(h - 1):  # (7e), u(0..H-2)
            for n_k in poly.normals:
                row = np.zeros(st.nv)
                row[a * nu + s_ * m : a * nu + (s_ + 1) * m] = n_k
                rows.append(row)
                upper.append(poly.offset * st.input_bounds_mps2[s_])
                kind.append(RowKind.INPUT)
                soft.append(False)
    plan = data.plan_position_m
    for a, b in st.pairs:
        for t in range(1, h + 1):
            (sa, fa), (sb, fb) = position_row(a, t), position_row(b, t)
            eta = _unit((plan[a] - plan[b])[t - 1 : t], (fa - fb)[None])[0]
            achieved = eta @ (plan[a, t - 1] - plan[b, t - 1])
            r = st.r_sep_m[t - 1]
            mid = eta @ (0.5 * (plan[a, t - 1] + plan[b, t - 1]))
            if st.split_separation or st.own_half:
                add(eta @ sa, eta @ fa - mid, r / 2, achieved / 2, t, RowKind.SEPARATION)
            if st.split_separation:
                add(-eta @ sb, mid - eta @ fb, r / 2, achieved / 2, t, RowKind.SEPARATION)
            else:
                add(eta @ (sa - sb), eta @ (fa - fb), r, achieved, t, RowKind.SEPARATION)
    for o in range(data.obstacle_position_m.shape[0]):
        for a in range(d):
            for t in range(1, h + 1):
                sa, fa = position_row(a, t)
                q_o = data.obstacle_position_m[o, t - 1]
                eta = _unit((plan[a, t - 1] - q_o)[None], (fa - q_o)[None])[0]
                achieved = eta @ (plan[a, t - 1] - q_o)
                r_o = data.obstacle_radius_m[o]
                add(eta @ sa, eta @ (fa - q_o), r_o, achieved, t, RowKind.OBSTACLE)
    return np.array(rows), np.array(upper), np.array(kind, dtype=np.int8), np.array(soft)


def _row_set(c: np.ndarray, upper: np.ndarray, kind: np.ndarray, soft: np.ndarray) -> np.ndarray:
    """The rows as a sorted table (the builders may order rows differently)."""
    table = np.column_stack([np.round(c, 9), np.round(upper, 9), kind, soft])
    return table[np.lexsort(table.T[::-1])]


_CASES = [
    (d, m, mode, n_obs, relax)
    for d, m, mode, n_obs, relax in itertools.product(
        (1, 2, 4), (2, 3), _MODES, (0, 2), (1, 3, 1_000_000)
    )
]


@pytest.mark.parametrize(("d", "m", "mode", "n_obs", "relax"), _CASES)
def test_vectorised_rows_equal_the_row_by_row_reference(
    d: int, m: int, mode: str, n_obs: int, relax: int
) -> None:
    st = _structure(d, m, mode=mode, relax=relax)
    data = _data(st, n_obs=n_obs, seed=d * 31 + m + n_obs)
    got = inequality_rows(st, data)
    expected = _reference_rows(st, data)
    assert got[0].shape == expected[0].shape
    np.testing.assert_allclose(_row_set(*got), _row_set(*expected), rtol=0, atol=2e-9)
    # The data of this case makes the relaxation matter somewhere.
    if relax == 1 and d > 1:
        assert expected[3].any()


def test_soft_rows_and_their_hard_twins_have_the_same_coefficients() -> None:
    st = _structure(4, 2)
    c, _, kind, soft = inequality_rows(st, _data(st, n_obs=2, seed=3))
    assert soft.any()
    hard_rows = {tuple(np.round(row, 12)) for row in c[~soft]}
    assert all(tuple(np.round(row, 12)) in hard_rows for row in c[soft])
    assert set(kind[soft].tolist()) <= {RowKind.SEPARATION, RowKind.OBSTACLE}


@pytest.mark.parametrize(("d", "m"), [(1, 2), (3, 2), (4, 3)])
def test_cached_equality_rows_and_linear_term_equal_fresh_ones(d: int, m: int) -> None:
    st = _structure(d, m)
    data = _data(st, n_obs=1, seed=7)
    a_eq, b_eq = equality_rows(st, data)
    assert a_eq is st.equality_matrix  # cached on the structure, read-only
    assert not a_eq.flags.writeable
    h, nu = st.horizon, st.nu
    rows, free = st._terminal_rows
    for a in range(d):
        block = np.zeros((m, st.nv))
        block[:, a * nu : (a + 1) * nu] = rows
        np.testing.assert_array_equal(a_eq[a * m : (a + 1) * m], block)
        expected_b = free @ data.x0[a] + st.terminal.g @ data.reference[h - 1]
        np.testing.assert_allclose(b_eq[a * m : (a + 1) * m], expected_b, atol=1e-12)
    # g's base: Γᵀ(2w Q̄ (Φx0 - X_r) + ρ Φx0), straight from the condensed matrices.
    phi, gamma = st.condensed
    qbar, _ = st.stage_weight_blocks
    for a, w in enumerate(st.weights):
        free_x = phi @ data.x0[a]
        rhs = 2.0 * w * qbar @ (free_x - data.reference[1:].reshape(-1)) + st.rho * free_x
        np.testing.assert_allclose(
            linear_term_base(st, data)[a], gamma.T @ rhs, rtol=1e-12, atol=1e-9
        )


# ------------------------------------------------------------------ compact rows


def test_block_rows_behave_like_their_dense_matrix() -> None:
    st = _structure(3, 2)
    data = _data(st, n_obs=1, seed=11)
    blocks, upper, _, _ = inequality_blocks(st, data)
    dense = np.asarray(blocks)
    assert isinstance(blocks, BlockRows)
    assert dense.shape == blocks.shape == (upper.size, st.nv)
    rng = np.random.default_rng(0)
    u = rng.normal(size=st.nv)
    np.testing.assert_allclose(blocks @ u, dense @ u, rtol=1e-13, atol=1e-12)
    rows = np.sort(rng.choice(upper.size, 40, replace=False))
    np.testing.assert_array_equal(blocks[rows], dense[rows])
    mask = rng.random(upper.size) < 0.3
    np.testing.assert_array_equal(blocks[mask], dense[mask])
    np.testing.assert_array_equal(blocks.toarray(), inequality_rows(st, data)[0])


def test_compact_and_dense_qps_are_the_same_qp() -> None:
    st = _structure(4, 2, mode="coupled+own")
    data = _data(st, n_obs=2, seed=5)
    dense, compact = build_qp(st, data), build_qp(st, data, compact=True)
    assert isinstance(compact.c, BlockRows) and isinstance(dense.c, np.ndarray)
    np.testing.assert_array_equal(np.asarray(compact.c), dense.c)
    for name in ("h", "g", "a_eq", "b_eq", "c_upper", "row_kind", "soft"):
        np.testing.assert_array_equal(getattr(compact, name), getattr(dense, name))


# ------------------------------------------------------ least-distance form (LDP)


def test_block_size_finds_the_members_blocks() -> None:
    st = _structure(3, 2)
    assert block_size(st.hessian) == st.nu
    dense = st.hessian.copy()
    dense[0, -1] = dense[-1, 0] = 1e-3
    assert block_size(dense) == st.nv


@pytest.mark.parametrize("coupled", [False, True])
def test_ldp_change_of_variables_preserves_cost_and_rows(coupled: bool) -> None:
    st = _structure(3, 2)
    h = st.hessian.copy()
    if coupled:  # a Hessian that is not block diagonal takes the dense path
        h[0, -1] = h[-1, 0] = 1e-2
    factor = LdpFactor(h)
    rng = np.random.default_rng(1)
    c = rng.normal(size=(7, st.nv))
    g = rng.normal(size=st.nv)
    v = rng.normal(size=st.nv)
    u = factor.back(v)  # u = L⁻ᵀ v
    np.testing.assert_allclose(0.5 * u @ h @ u, 0.5 * v @ v, rtol=1e-10)
    np.testing.assert_allclose(g @ u, factor.linear(g) @ v, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(c @ u, factor.rows(c) @ v, rtol=1e-10, atol=1e-10)


def test_ldp_factor_refuses_a_hessian_that_is_not_positive_definite() -> None:
    h = _structure(2, 2).hessian.copy()
    h[3, 3] = -1.0
    with pytest.raises(ModelError, match="positive definite"):
        LdpFactor(h)


@pytest.mark.parametrize("mode", _MODES)
def test_compact_rows_solve_to_the_dense_solution(mode: str) -> None:
    st = _structure(3, 2, mode=mode)
    for seed in range(3):
        data = _feasible_data(st, n_obs=1, seed=40 + seed)
        dense = QpWorkspace().solve(build_qp(st, data))
        compact = QpWorkspace().solve(build_qp(st, data, compact=True))
        assert dense.solved and compact.solved
        assert dense.u is not None and compact.u is not None
        np.testing.assert_allclose(compact.u, dense.u, rtol=0, atol=1e-7)
        assert compact.max_violation <= 1e-6


@pytest.mark.parametrize("seed", range(3))
def test_compact_rows_solve_to_the_dense_solution_with_proxsuite(seed: int) -> None:
    # proxsuite calls the QPs with soft rows above infeasible (it did before the compact
    # rows too); these instances of test_solver.py have none.
    st = solver_cases._structure(3, 2)
    data = solver_cases._data(st, seed)
    dense = QpWorkspace("proxsuite").solve(build_qp(st, data))
    compact = QpWorkspace("proxsuite").solve(build_qp(st, data, compact=True))
    assert dense.u is not None and compact.u is not None
    np.testing.assert_allclose(compact.u, dense.u, rtol=0, atol=1e-5)
    reference = QpWorkspace().solve(build_qp(st, data, compact=True)).u
    assert reference is not None
    np.testing.assert_allclose(compact.u, reference, rtol=0, atol=1e-5)


def test_one_workspace_over_changing_compact_qps_equals_fresh_ones() -> None:
    # A new C every step (rows transformed anew), ADMM iterations in between (same rows,
    # new g: the cached rows are reused), and a neighbourhood that changes size.
    warm = QpWorkspace()
    structures = {d: _structure(d, 2) for d in (2, 3)}
    rng = np.random.default_rng(2)
    for k, d in enumerate([3, 3, 2, 3, 2, 2]):
        st = structures[d]
        qp = build_qp(st, _feasible_data(st, n_obs=1, seed=60 + k), compact=True)
        for _ in range(3):
            qp = dataclasses.replace(qp, g=qp.g + rng.normal(scale=5.0, size=qp.g.shape))
            got, fresh = warm.solve(qp), QpWorkspace().solve(qp)
            assert got.u is not None and fresh.u is not None
            np.testing.assert_allclose(got.u, fresh.u, rtol=0, atol=1e-7)


@pytest.mark.parametrize("mode", _MODES)
def test_rounds_started_from_the_last_active_set_reach_the_one_round_solution(mode: str) -> None:
    # From an empty working set, only the violated rows come in, round after round; each
    # round's DAQP model starts from the previous round's active set (slack bounds
    # included). With every row in the first working set there is one cold round.
    st = _structure(4, 2, mode=mode)
    for seed in range(3):
        qp = build_qp(st, _feasible_data(st, n_obs=2, seed=70 + seed), compact=True)
        assert qp.soft.any()
        rounds = QpWorkspace(add_margin=0.0).solve(qp)
        one = QpWorkspace(keep_slack=1e9).solve(qp, hint=np.zeros(qp.nv))
        assert rounds.solved and one.solved and one.rounds == 1
        assert rounds.rounds >= 3
        assert rounds.u is not None and one.u is not None
        np.testing.assert_allclose(rounds.u, one.u, rtol=0, atol=1e-7)


@pytest.mark.parametrize("compact", [False, True])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_rows_raise_model_error(compact: bool, bad: float) -> None:
    st = _structure(2, 2)
    qp = build_qp(st, _data(st, n_obs=1, seed=0), compact=compact)
    if isinstance(qp.c, BlockRows):
        block = np.array(qp.c.block)
        block[5, 1] = bad
        c: np.ndarray | BlockRows = BlockRows(block, qp.c.members, qp.c.dense)
    else:
        c = np.array(qp.c)
        c[-3, 4] = bad
    with pytest.raises(ModelError, match="C contains"):
        QpWorkspace().solve(dataclasses.replace(qp, c=c))
    with pytest.raises(ModelError, match="hint"):
        QpWorkspace().solve(qp, hint=np.full(qp.nv, bad))


# ------------------------------------------------------------- local controller


_FLOCK = FlockParams(dim=2, horizon=8, r_sep_m=3.0, r_comm_m=6.0, max_speed_mps=2.0)


def _controllers(n: int) -> list[LocalController]:
    admm = AdmmParams(rho=5.0)
    model = DoubleIntegrator(_FLOCK.dim, _FLOCK.sample_time_s)
    q, r = stage_weights(_FLOCK)
    bounds, alpha = admm_adjustments(_FLOCK, admm)
    terminal = terminal_design(model, q, r)
    return [LocalController(i, n, _FLOCK, admm, terminal, bounds, alpha) for i in range(n)]


def test_local_controllers_qp_is_the_qp_built_from_scratch() -> None:
    ctrls = _controllers(3)
    states = np.array([[0.0, 0.0, 0.5, 0.0], [3.5, 0.5, -0.5, 0.0], [1.0, 3.0, 0.0, -0.3]])
    model = DoubleIntegrator(2, _FLOCK.sample_time_s)
    ref = reference_trajectory(model, np.array([1.0, 1.0, 0.2, 0.0]), _FLOCK.horizon)
    obs_pos, obs_r = obstacle_predictions(
        [(np.array([2.0, -2.5]), np.zeros(2), 1.5)], _FLOCK.sample_time_s, _FLOCK.horizon, 2
    )
    anns = [
        c.announce(0, states[c.vehicle], ref, tuple(j for j in range(3) if j != c.vehicle))
        for c in ctrls
    ]
    mine: list[StateAnnouncement] = [a for group in anns for a in group if a.receiver == 0]
    own = ctrls[0]
    own.begin_step(ref, mine, obs_pos, obs_r)
    got = own.current_qp()
    # From scratch: members (0, 1, 2), Z and the linearisation from the announced plans.
    st = own.structure(3)
    warm0, _ = own.warm_plan(states[0], ref)
    z = np.stack([warm0, *(a.plan for a in sorted(mine, key=lambda a: a.sender))])
    data = ProblemData(states, ref, z, np.zeros_like(z), z[:, :, :2], obs_pos, obs_r)
    expected = build_qp(st, data)
    np.testing.assert_allclose(got.g, expected.g, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(np.asarray(got.c), expected.c, rtol=0, atol=1e-12)
    for name in ("h", "a_eq", "b_eq", "c_upper", "row_kind", "soft"):
        np.testing.assert_allclose(getattr(got, name), getattr(expected, name), atol=1e-12)
    # Messages share read-only arrays; nobody can write through them.
    plans = own.solve()
    assert plans and all(not p.plan.flags.writeable for p in plans)
    with pytest.raises(ValueError):
        plans[0].plan[0, 0] = 1.0


def _reference_warm_plan(
    ctrl: LocalController, prev: np.ndarray | None, state: np.ndarray, ref: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The warm plan with numpy vectors: shifted inputs governed into the polygons, κ."""
    flock, h, m = _FLOCK, _FLOCK.horizon, _FLOCK.dim
    model = DoubleIntegrator(m, flock.sample_time_s)
    k = ctrl._terminal.k
    off = ctrl.structure(1).polytope.offset
    vmax = off * flock.max_speed_mps

    def saturate(u: np.ndarray, limit: float) -> np.ndarray:
        norm = float(np.linalg.norm(u))
        return u if norm <= limit else u * (limit / norm)

    x = np.array(state, dtype=float)
    states, inputs = np.empty((h, 2 * m)), np.empty((h, m))
    for t in range(h):
        if t == h - 1:
            u = k @ (x - ref[h - 1])
        else:
            if prev is not None:
                u = prev[t + 1] if t + 1 < h - 1 else k @ (x - ref[t])
            else:
                u = brake_input(x, flock)
            umax = off * ctrl.structure(1).input_bounds_mps2[t]
            u = saturate(u, umax)
            nxt = x[m:] + flock.sample_time_s * u
            speed = float(np.linalg.norm(nxt))
            if speed > vmax:
                u = saturate((nxt * (vmax / speed) - x[m:]) / flock.sample_time_s, umax)
        x = model.a @ x + model.b @ u
        states[t], inputs[t] = x, u
    return states, inputs


@pytest.mark.parametrize("seed", range(5))
def test_scalar_warm_plan_equals_the_vector_rollout(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ctrl = _controllers(2)[0]
    model = DoubleIntegrator(2, _FLOCK.sample_time_s)
    ref = reference_trajectory(model, rng.normal(size=4), _FLOCK.horizon)
    state = np.concatenate([rng.normal(size=2), rng.uniform(-2.5, 2.5, size=2)])
    # No plan yet (braking), then the shifted inputs of a previous plan that overshoot.
    got = ctrl.warm_plan(state, ref)
    expected = _reference_warm_plan(ctrl, None, state, ref)
    np.testing.assert_allclose(got[0], expected[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[1], expected[1], rtol=0, atol=1e-12)
    prev = rng.normal(scale=3.0, size=(_FLOCK.horizon, 2))
    ctrl._own_inputs = prev
    got = ctrl.warm_plan(state, ref)
    expected = _reference_warm_plan(ctrl, prev, state, ref)
    np.testing.assert_allclose(got[0], expected[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[1], expected[1], rtol=0, atol=1e-12)
