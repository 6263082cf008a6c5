"""Committed plans and the safety filter: separation that holds whatever ADMM does.

The property tests are adversarial: ADMM stopped after one iteration at any ρ, lost
announcements, late controllers, a controller that departs mid-flight; the flock is
asserted to keep r_n (not just r_n − α) between every pair at every executed step, and
r_o from every static obstacle.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from groundstation.control.committed import (
    FIRST_INPUT_WEIGHT,
    LATER_INPUT_DECAY,
    CommittedPlan,
    SafetyFilter,
    braking_plan,
    in_range,
    rollout,
    safety_range_m,
    separation_bound,
)
from groundstation.control.dmpc import DmpcController, StepFaults
from groundstation.control.geometry import inscribed_polytope
from groundstation.control.model import DoubleIntegrator
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.types import FlockState, Obstacle, Reference
from sim.flock import advance_obstacles, step_flock
from sim.runner import run_scenario
from sim.scenario import load_builtin, with_overrides

# Small enough to run many examples: H = 8, r_n = 1 m, v̄ = ū = 1.
_FLOCK = FlockParams(
    dim=2,
    horizon=8,
    max_speed_mps=1.0,
    max_accel_mps2=1.0,
    r_sep_m=1.0,
    r_comm_m=1.5,
    r_obs_m=1.0,
)
_TOL = 1e-6


def _pairwise_min(position_m: np.ndarray) -> float:
    n = position_m.shape[0]
    return min(
        (
            float(np.linalg.norm(position_m[i] - position_m[j]))
            for i, j in itertools.combinations(range(n), 2)
        ),
        default=np.inf,
    )


# ----------------------------------------------------------------- the plan itself


def test_a_commitment_seen_later_drops_the_flown_steps_and_stays_at_rest() -> None:
    x0 = np.array([0.0, 0.0, 0.8, 0.0])
    plan = braking_plan(3, x0, _FLOCK)
    later = plan.at(5)
    assert later.k == 5
    np.testing.assert_allclose(later.states[:-2], plan.states[2:])
    np.testing.assert_allclose(later.inputs[:-2], plan.inputs[2:])
    np.testing.assert_allclose(later.inputs[-2:], 0.0)
    np.testing.assert_allclose(later.states[-1, :2], plan.states[-1, :2])  # where it stopped
    np.testing.assert_allclose(later.states[-1, 2:], 0.0)
    assert plan.at(3 + 50).positions_m.tolist() == [plan.states[-1, :2].tolist()] * 8
    with pytest.raises(ValueError, match="cannot be seen"):
        plan.at(2)


def test_the_braking_plan_stops_inside_the_input_polygon_and_follows_the_model() -> None:
    model = DoubleIntegrator(2, _FLOCK.sample_time_s)
    x0 = np.array([1.0, -2.0, 0.5, 0.5])
    plan = braking_plan(0, x0, _FLOCK)
    poly = inscribed_polytope(2, _FLOCK.polygon_sides)
    assert np.all(plan.inputs @ poly.normals.T <= poly.offset * _FLOCK.max_accel_mps2 + 1e-12)
    np.testing.assert_allclose(plan.states[-1, 2:], 0.0, atol=1e-12)  # at rest
    np.testing.assert_allclose(plan.states, rollout(model, x0, plan.inputs))
    # the velocity only shrinks, along its own direction
    speeds = np.linalg.norm(plan.states[:, 2:], axis=1)
    assert np.all(np.diff(speeds) <= 1e-12)


def test_the_safety_range_is_two_plans_of_travel_plus_r_n() -> None:
    # 2 H T_s v̄ + r_n; the paper's numbers: 2 · 15 · 0.1 · 3 + 5 = 14 m
    assert safety_range_m(_FLOCK) == pytest.approx(2 * 8 * 0.1 * 1.0 + 1.0)
    assert safety_range_m(load_builtin("paper").flock) == pytest.approx(14.0)
    positions = np.array([[0.0, 0.0], [2.5, 0.0], [2.7, 0.0]])
    assert in_range(positions, 2.6) == [[1], [0, 2], [1]]


def test_the_separation_bound_adds_both_halves_of_each_pair() -> None:
    slacks = [[(1, 0.1), (2, 0.5)], [(0, 0.2)], [(0, 0.0)]]
    assert separation_bound(slacks, 1.0) == pytest.approx(1.3)  # pair (0, 1); (0, 2): 1.5
    assert separation_bound([[(1, 0.1)], []], 1.0) == np.inf  # 1 does not report 0


# ----------------------------------------------------------------- one filter step


def _pair_commitments(gap_m: float, closing_mps: float) -> tuple[CommittedPlan, CommittedPlan]:
    """Two vehicles on the x axis ``gap_m`` apart, closing at ``closing_mps`` each."""
    a = braking_plan(0, np.array([0.0, 0.0, closing_mps, 0.0]), _FLOCK)
    b = braking_plan(0, np.array([gap_m, 0.0, -closing_mps, 0.0]), _FLOCK)
    return a, b


def test_the_shifted_commitment_meets_every_row_of_the_next_filter() -> None:
    a, b = _pair_commitments(2.0, 0.5)
    filt = SafetyFilter(_FLOCK, _FLOCK.r_sep_m)
    # one step flown along the plan, then seen from k = 1
    x1 = a.states[0]
    own, other = a.at(1), b.at(1)
    nominal = np.tile([1.0, 0.0], (_FLOCK.horizon, 1))  # straight at the other one
    qp, warm = filt.build(
        x1, nominal, own, other.positions_m[None], np.zeros((0, 8, 2)), np.zeros(0)
    )
    assert not qp.soft.any()  # nothing to relax: the model was followed exactly
    u = warm.reshape(-1)
    assert np.all(np.asarray(qp.c) @ u <= qp.c_upper + 1e-9)
    np.testing.assert_allclose(qp.a_eq @ u, qp.b_eq, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    gap=st.floats(1.2, 2.5),
    closing=st.floats(0.0, 0.6),
    angle=st.floats(0.0, 2 * np.pi),
    push=st.floats(0.0, 1.0),
)
def test_two_filters_keep_their_halves_whatever_their_nominal_inputs(
    gap: float, closing: float, angle: float, push: float
) -> None:
    a, b = _pair_commitments(gap, closing)
    assume(np.min(np.linalg.norm(a.positions_m - b.positions_m, axis=1)) >= _FLOCK.r_sep_m)
    filt_a, filt_b = SafetyFilter(_FLOCK, 1.0), SafetyFilter(_FLOCK, 1.0)
    direction = np.array([np.cos(angle), np.sin(angle)])
    nominal_a = np.tile(push * direction, (8, 1))  # anything within ū
    nominal_b = np.tile(-push * direction + [-push, 0.0], (8, 1)) / 2.0
    none = np.zeros((0, 8, 2))
    ra = filt_a.solve(
        0, np.array([0.0, 0.0, closing, 0.0]), nominal_a, a, b.positions_m[None], none, np.zeros(0)
    )
    rb = filt_b.solve(
        0, np.array([gap, 0.0, -closing, 0.0]), nominal_b, b, a.positions_m[None], none, np.zeros(0)
    )
    assert not ra.fallback and not rb.fallback
    distance = np.linalg.norm(ra.plan.positions_m - rb.plan.positions_m, axis=1)
    assert distance.min() >= _FLOCK.r_sep_m - _TOL  # at every step, and so at rest after
    for r in (ra, rb):
        assert np.all(np.linalg.norm(r.plan.inputs, axis=1) <= _FLOCK.max_accel_mps2 + 1e-12)
        assert np.all(np.linalg.norm(r.plan.states[:, 2:], axis=1) <= _FLOCK.max_speed_mps + _TOL)
        np.testing.assert_allclose(r.plan.states[-1, 2:], 0.0, atol=1e-6)
    # the certificate: r_n plus both halves' slack at the executed step
    bound = 1.0 + float(ra.half_slack_m[0]) + float(rb.half_slack_m[0])
    assert distance[0] >= bound - _TOL


def test_a_safe_nominal_input_passes_unchanged() -> None:
    a, b = _pair_commitments(2.5, 0.0)  # at rest, far apart for r_n = 1
    filt = SafetyFilter(_FLOCK, 1.0)
    nominal = np.tile([0.0, 0.3], (8, 1))  # sideways
    r = filt.solve(
        0,
        np.array([0.0, 0.0, 0.0, 0.0]),
        nominal,
        a,
        b.positions_m[None],
        np.zeros((0, 8, 2)),
        np.zeros(0),
    )
    assert not r.changed
    np.testing.assert_allclose(r.plan.inputs[0], nominal[0], atol=1e-3)


def test_a_moving_obstacle_is_kept_off_its_ray_not_just_for_the_horizon() -> None:
    flock = dataclasses.replace(_FLOCK, r_obs_m=0.5)
    filt = SafetyFilter(flock, 1.0)
    own = braking_plan(0, np.zeros(4), flock)  # at rest at the origin
    t = flock.sample_time_s * np.arange(1, 9)
    # An obstacle 3 m to the east coming west at 0.5 m/s: after the horizon it is still
    # 2.6 m away, but it will pass over the origin.
    obstacle = np.stack([3.0 - 0.5 * t, np.zeros(8)], axis=1)[None]
    r = filt.solve(
        0, np.zeros(4), np.zeros((8, 2)), own, np.zeros((0, 8, 2)), obstacle, np.array([0.5])
    )
    assert r.relaxed  # the plan at rest on the ray was not safe: the row is relaxed
    # ... and the new plan moves off the ray as far as one plan allows
    assert abs(float(r.plan.positions_m[-1, 1])) > abs(float(own.positions_m[-1, 1]))


def _full_filter_qp(
    flock: FlockParams, x0: np.ndarray, nominal: np.ndarray
) -> tuple[np.ndarray, ...]:
    """The filter's QP without mates or obstacles, every speed row in, written out here:
    Σ_s w_s ||u(s) − u_nom(s)||², (3), the ū and v̄ polygons, p(H) = 0."""
    h, m = flock.horizon, flock.dim
    poly = inscribed_polytope(m, flock.polygon_sides)
    phi, gamma = DoubleIntegrator(m, flock.sample_time_s).prediction(h)
    gamma_p = gamma.reshape(h, 2 * m, h * m)[:, m:]
    p0 = phi.reshape(h, 2 * m, 2 * m)[:, m:] @ x0  # (H, m): p without inputs
    w = np.repeat(LATER_INPUT_DECAY ** np.arange(h), m)
    w[:m] = FIRST_INPUT_WEIGHT
    speed = np.einsum("km,tmv->tkv", poly.normals, gamma_p[: h - 1]).reshape(-1, h * m)
    speed_b = (poly.offset * flock.max_speed_mps - p0[: h - 1] @ poly.normals.T).reshape(-1)
    inputs = np.kron(np.eye(h), poly.normals)
    a = np.vstack([gamma_p[h - 1], speed, inputs])
    upper = np.concatenate(
        [-p0[h - 1], speed_b, np.full(inputs.shape[0], poly.offset * flock.max_accel_mps2)]
    )
    lower = np.full(upper.size, -1e30)
    lower[:m] = upper[:m]
    sense = np.zeros(upper.size, dtype=np.int32)
    sense[:m] = 5  # equality
    return np.diag(2.0 * w), -2.0 * w * nominal.reshape(-1), a, upper, lower, sense


# v̄ = 0.5 m/s with ū = 1 m/s² and H = 8: a plan can speed up to v̄ and still stop
# within H, so speed rows bind in the middle of the horizon.
_SLOW = dataclasses.replace(_FLOCK, max_speed_mps=0.5)


@settings(max_examples=80, deadline=None)
@given(
    speed=st.floats(0.0, 1.0),
    angle=st.floats(0.0, 2 * np.pi),
    push=st.floats(0.0, 1.0),
    turn=st.floats(0.0, 2 * np.pi),
)
def test_the_speed_rows_the_filter_leaves_out_cannot_bind(
    speed: float, angle: float, push: float, turn: float
) -> None:
    # Speeds up to v̄ and any nominal input: the filter's plan is the optimum of the QP
    # with every speed row, though it leaves out those that no plan ending at rest can reach.
    import daqp

    flock = _SLOW
    poly = inscribed_polytope(2, flock.polygon_sides)
    direction = np.array([np.cos(angle), np.sin(angle)])
    x0 = np.concatenate([[0.0, 0.0], speed * poly.offset * flock.max_speed_mps * direction])
    own = braking_plan(0, x0, flock)
    along = push * flock.max_accel_mps2 * np.array([np.cos(turn), np.sin(turn)])
    nominal = np.tile(along, (flock.horizon, 1))
    filt = SafetyFilter(flock, flock.r_sep_m)
    none = np.zeros((0, flock.horizon, 2))
    qp, _ = filt.build(x0, nominal, own, none, none, np.zeros(0))
    k = poly.normals.shape[0]
    assert flock.horizon * k <= qp.c.shape[0] < (2 * flock.horizon - 1) * k  # some left out
    r = filt.solve(0, x0, nominal, own, none, none, np.zeros(0))
    x, _, flag, _ = daqp.solve(*_full_filter_qp(flock, x0, nominal), primal_tol=1e-7)
    assert flag == 1 and not r.fallback
    np.testing.assert_allclose(r.plan.inputs.reshape(-1), x, atol=1e-9)
    speeds = r.plan.states[:-1, 2:] @ poly.normals.T
    assert speeds.max() <= poly.offset * flock.max_speed_mps + 1e-9


def test_the_filter_leaves_out_every_speed_row_where_a_plan_to_rest_cannot_reach_v_bar() -> None:
    # _FLOCK: v̄ = ū = 1, H = 8: a plan that ends at rest is slower than (H − t) T_s ū
    # <= 0.7 m/s < v̄ cos(π/8) at every t, so no speed row can bind.
    filt = SafetyFilter(_FLOCK, _FLOCK.r_sep_m)
    x0 = np.array([0.0, 0.0, 0.3, 0.0])
    none = np.zeros((0, 8, 2))
    qp, _ = filt.build(x0, np.zeros((8, 2)), braking_plan(0, x0, _FLOCK), none, none, np.zeros(0))
    assert qp.c.shape[0] == 8 * inscribed_polytope(2, _FLOCK.polygon_sides).normals.shape[0]


# ----------------------------------------------------------------- the flock, adversarially


@st.composite
def _flocks(draw: st.DrawFn) -> tuple[FlockParams, np.ndarray, np.ndarray, list[Obstacle]]:
    dim = draw(st.sampled_from([2, 3]))
    flock = dataclasses.replace(_FLOCK, dim=dim)
    n = draw(st.integers(3, 5))
    spacing = 1.25
    cells = list(itertools.product(range(3), repeat=dim))
    chosen = draw(st.permutations(cells))[:n]
    jitter = draw(st.lists(st.floats(-0.1, 0.1), min_size=n * dim, max_size=n * dim))
    position = spacing * np.array(chosen, dtype=float) + np.reshape(jitter, (n, dim))
    speed = draw(st.lists(st.floats(-0.3, 0.3), min_size=n * dim, max_size=n * dim))
    velocity = np.reshape(speed, (n, dim))
    obstacles = []
    if draw(st.booleans()):
        far = spacing * 2 + 2.0
        at = np.zeros(dim)
        at[0] = far
        obstacles.append(Obstacle(at, np.zeros(dim), 0.8))
    return flock, position, velocity, obstacles


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    case=_flocks(),
    rho=st.sampled_from([1.0, 10.0, 100.0, 1000.0]),
    seed=st.integers(0, 2**31 - 1),
)
def test_no_pair_comes_closer_than_r_n_whatever_admm_and_the_messages_do(
    case: tuple[FlockParams, np.ndarray, np.ndarray, list[Obstacle]], rho: float, seed: int
) -> None:
    flock, position, velocity, obstacles = case
    n = position.shape[0]
    # The invariant must hold at the start: the first commitments (braking) keep r_n.
    plans = [braking_plan(0, np.concatenate([position[i], velocity[i]]), flock) for i in range(n)]
    for a, b in itertools.combinations(plans, 2):
        assume(np.min(np.linalg.norm(a.positions_m - b.positions_m, axis=1)) >= flock.r_sep_m)
    for p in plans:
        for o in obstacles:
            assume(np.min(np.linalg.norm(p.positions_m - o.position_m, axis=1)) >= o.radius_m)
    rng = np.random.default_rng(seed)
    admm = AdmmParams(rho=rho, max_iterations=10, epsilon=0.1)
    ctrl = DmpcController(flock, admm, n)
    # Everyone is pulled to the same point: the flock has to pack.
    reference = Reference(position.mean(axis=0), np.zeros(flock.dim))
    state = FlockState(position, velocity)
    departed: frozenset[int] = frozenset()
    for k in range(14):
        if k == 6:
            departed = frozenset({int(rng.integers(n))})
        pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
        lost = frozenset(p for p in pairs if rng.random() < 0.15)
        late = frozenset(int(i) for i in range(n) if rng.random() < 0.15) - departed
        faults = StepFaults(max_iterations=1, lost=lost, late=late, departed=departed)
        out = ctrl.step(state, reference, obstacles, faults=faults)
        u = out.input_mps2
        assert np.all(np.linalg.norm(u, axis=1) <= flock.max_accel_mps2 + 1e-9)
        state = step_flock(state, u, flock.sample_time_s)
        assert _pairwise_min(state.position_m) >= flock.r_sep_m - _TOL, f"step {k}"
        for o in obstacles:
            clearance = np.linalg.norm(state.position_m - o.position_m, axis=1) - o.radius_m
            assert clearance.min() >= -_TOL, f"step {k}"
        obstacles = list(advance_obstacles(tuple(obstacles), flock.sample_time_s))


def test_stale_plans_make_a_vehicle_keep_its_commitment_not_guess() -> None:
    flock = _FLOCK
    position = np.array([[0.0, 0.0], [1.2, 0.0], [0.0, 1.2]])
    ctrl = DmpcController(flock, AdmmParams(rho=10.0), 3)
    state = FlockState(position, np.zeros((3, 2)))
    reference = Reference(np.array([0.6, 0.6]), np.zeros(2))
    ctrl.step(state, reference, ())
    commitment = ctrl.controllers[0].commitment(1, state.stacked()[0])
    lost = frozenset({(1, 0)})  # 0 hears nothing from 1 this step
    out = ctrl.step(state, reference, (), faults=StepFaults(lost=lost))
    assert out.stats.kept >= 1 and ctrl.last_results[0].kept
    np.testing.assert_allclose(out.input_mps2[0], commitment.next_input)


def test_the_paper_flock_with_admm_cut_to_one_iteration_keeps_r_n_while_it_gathers() -> None:
    # ρ = 10 and one iteration leave the plans far from consensus while the flock gathers
    # (the paper's controller alone comes to 4.05 m in these 80 steps).
    scenario = with_overrides(load_builtin("paper"), rho=10.0, max_iterations=1)
    ctrl = DmpcController(scenario.flock, scenario.admm, scenario.initial_state.n)
    result = run_scenario(scenario, ctrl, steps=80)
    assert result.metrics.min_separation_m >= scenario.flock.r_sep_m - _TOL
    assert result.metrics.min_obstacle_clearance_m >= -_TOL
    bounds = [r.stats.separation_bound_m for r in result.records]
    assert min(bounds) >= scenario.flock.r_sep_m - _TOL
    fallbacks = sum(r.stats.kept for r in result.records)
    assert fallbacks <= 0.001 * 80 * scenario.initial_state.n  # the aim: ≤ 0.1 %
