"""Consensus ADMM (22)-(24) by messages and Algorithm 1: behaviour, not just that it runs."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from groundstation.control import admm as admm_module
from groundstation.control import dmpc as dmpc_module
from groundstation.control.admm import (
    ConsensusMessage,
    InProcessTransport,
    Message,
    PlanMessage,
    StateAnnouncement,
    brake_input,
    stopping_vehicles,
)
from groundstation.control.centralized import CentralizedController
from groundstation.control.dmpc import DmpcController
from groundstation.control.graph import neighbour_sets
from groundstation.control.model import DoubleIntegrator, lemma1_bounds
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.problem import reference_trajectory
from groundstation.control.types import FlockState, Reference, StepRecord
from groundstation.errors import ModelError
from sim.flock import step_flock
from sim.runner import INPUT_BOUND_SLACK, run_scenario
from sim.scenario import load_builtin, scenario_from_mapping, with_overrides

# A small 2-D case whose separation constraints are inactive: r_sep = 0.5 m while the
# vehicles are 6-13 m apart, within r_c = 9 m of some but not all of the others.
_LOOSE = FlockParams(dim=2, horizon=10, r_sep_m=0.5, r_comm_m=9.0, max_speed_mps=3.0)
_POSITIONS = np.array([[0.0, 0.0], [6.0, 1.0], [-4.0, 5.0], [2.0, -7.0]])
_VELOCITIES = np.array([[0.5, 0.0], [0.0, -0.5], [0.3, 0.3], [-0.2, 0.4]])
_REFERENCE = Reference(np.array([1.0, 2.0]), np.array([1.0, 1.0]))


def _loose_state() -> FlockState:
    return FlockState(_POSITIONS, _VELOCITIES)


def test_loose_case_is_what_it_claims() -> None:
    sets = neighbour_sets(_POSITIONS, _LOOSE.r_comm_m)
    assert all(sets)  # every neighbourhood non-empty
    assert any(len(s) < len(_POSITIONS) - 1 for s in sets)  # the graph is not complete
    dist = [np.linalg.norm(a - b) for a, b in itertools.combinations(_POSITIONS, 2)]
    assert min(dist) > 10 * _LOOSE.r_sep_m


# ------------------------------------------------- (a) consensus reaches Problem 1


def test_converged_dmpc_matches_centralized_when_separation_is_inactive() -> None:
    # With the coupling rows inactive both problems separate into one tracking problem
    # per vehicle, and ADMM at consensus must return Problem 1's inputs.
    admm = AdmmParams(rho=10.0, max_iterations=200, epsilon=1e-6)
    dmpc = DmpcController(_LOOSE, admm, 4)
    central = CentralizedController(_LOOSE, 4)
    state, reference = _loose_state(), _REFERENCE
    for _ in range(2):  # the first step, then one warm-started step
        out = dmpc.step(state, reference, ())
        ref_out = central.step(state, reference, ())
        assert out.stats.converged and out.stats.residual <= 1e-6
        assert out.stats.iterations < admm.max_iterations
        assert out.stats.fallbacks == 0 and ref_out.stats.fallbacks == 0
        np.testing.assert_allclose(out.input_mps2, ref_out.input_mps2, rtol=0, atol=1e-3)
        # Not trivially equal: the inputs do something (some are on the bound ū).
        assert np.max(np.linalg.norm(out.input_mps2, axis=1)) > 1.0
        state = step_flock(state, ref_out.input_mps2, _LOOSE.sample_time_s)
        reference = reference.at(_LOOSE.sample_time_s)


# ------------------------------------------------------ (b) the residual shrinks


def test_consensus_residual_decreases_with_iterations() -> None:
    residuals = []
    for cap in (1, 4, 16, 64):
        ctrl = DmpcController(_LOOSE, AdmmParams(rho=10.0, max_iterations=cap, epsilon=0.0), 4)
        out = ctrl.step(_loose_state(), _REFERENCE, ())
        assert out.stats.iterations == cap and not out.stats.converged
        assert out.stats.residual == pytest.approx(max(ctrl.last_residuals))
        residuals.append(out.stats.residual)
    assert all(later < earlier for earlier, later in itertools.pairwise(residuals))
    assert residuals[-1] < 1e-3 * residuals[0]


# ------------------------------------------------------------------- (c) messages


def test_messages_go_only_to_neighbours(monkeypatch: pytest.MonkeyPatch) -> None:
    transports: list[InProcessTransport] = []
    log: list[Message] = []

    class Recording(InProcessTransport):
        """Keeps every message sent and checks every delivery."""

        def __init__(self) -> None:
            super().__init__()
            transports.append(self)

        def send(self, message: Message) -> None:
            log.append(message)
            super().send(message)

        def receive(self, receiver: int) -> list[Message]:
            got = super().receive(receiver)
            assert all(m.receiver == receiver for m in got)
            return got

    monkeypatch.setattr(dmpc_module, "InProcessTransport", Recording)
    admm = AdmmParams(max_iterations=3, epsilon=0.0)
    ctrl = DmpcController(_LOOSE, admm, 4)
    # What each local controller itself returns from solve(), by controller.
    returned: list[tuple[int, list[PlanMessage]]] = []
    for local in ctrl.controllers:

        def solve(
            vehicle: int = local.vehicle, inner: Callable[[], list[PlanMessage]] = local.solve
        ) -> list[PlanMessage]:
            msgs = inner()
            returned.append((vehicle, msgs))
            return msgs

        monkeypatch.setattr(local, "solve", solve)
    ctrl.step(_loose_state(), _REFERENCE, ())

    sets = neighbour_sets(_POSITIONS, _LOOSE.r_comm_m)
    assert len(returned) == 4 * admm.max_iterations
    for vehicle, msgs in returned:
        assert sorted(m.receiver for m in msgs) == sorted(sets[vehicle])  # one x_ji per j
        assert all(m.sender == vehicle for m in msgs)
    assert len(transports) == 1
    for msg in log:
        assert msg.receiver in sets[msg.sender], msg
        assert msg.k == 0
    degree_sum = sum(len(s) for s in sets)
    assert sum(isinstance(m, StateAnnouncement) for m in log) == degree_sum
    for it in range(1, admm.max_iterations + 1):
        plans = [m for m in log if isinstance(m, PlanMessage) and m.iteration == it]
        zs = [m for m in log if isinstance(m, ConsensusMessage) and m.iteration == it]
        assert len(plans) == len(zs) == degree_sum
    # Nothing was left undelivered.
    assert all(transports[0].receive(i) == [] for i in range(4))


def test_in_process_transport_delivers_only_to_the_receiver() -> None:
    transport = InProcessTransport()
    plan = np.zeros((3, 4))
    msgs = [PlanMessage(0, r, 5, 1, plan) for r in (1, 2, 1)]
    for msg in msgs:
        transport.send(msg)
    assert transport.sent == 3
    assert transport.receive(1) == [msgs[0], msgs[2]]
    assert transport.receive(1) == []  # taken
    assert transport.receive(0) == []
    assert transport.receive(2) == [msgs[1]]


# ----------------------------------------------------------- (d), (e) fallbacks


_HEAD_ON = FlockParams(dim=2, horizon=10, r_sep_m=5.0, r_comm_m=7.0, max_speed_mps=3.0)
_AT_REST = Reference(np.zeros(2), np.zeros(2))


def _head_on_state() -> FlockState:
    # 1 m apart, closing at 4 m/s: far inside r_sep and no input within ū can fix t = 1.
    return FlockState(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[2.0, 0.0], [-2.0, 0.0]]))


def _over_speed_state() -> FlockState:
    # Vehicle 0 at 5 m/s > v̄ = 3: one step of ū = 2 m/s² leaves 4.8 m/s, so the speed row
    # at t = 1 of its local problem cannot hold. Vehicle 1 is out of range (own problem).
    return FlockState(np.array([[0.0, 0.0], [30.0, 0.0]]), np.array([[3.0, 4.0], [0.0, 0.0]]))


def test_infeasible_local_problem_falls_back_within_the_input_bound() -> None:
    ctrl = DmpcController(_HEAD_ON, AdmmParams(), 2)
    out = ctrl.step(_over_speed_state(), _AT_REST, ())
    assert out.stats.infeasible == out.stats.iterations  # every solve of P_0, none of P_1
    assert out.stats.fallbacks == 1
    assert out.fallback_mask.tolist() == [True, False]
    assert np.all(np.isfinite(out.input_mps2))
    norms = np.linalg.norm(out.input_mps2, axis=1)
    assert np.all(norms <= _HEAD_ON.max_accel_mps2 * (1.0 + INPUT_BOUND_SLACK))
    # The fallback slows the speeding vehicle down, at (nearly) full ū.
    velocity = _over_speed_state().velocity_mps[0]
    assert out.input_mps2[0] @ velocity < -0.9 * _HEAD_ON.max_accel_mps2 * 5.0


def test_infeasible_problem_1_falls_back_within_the_input_bound() -> None:
    ctrl = CentralizedController(_HEAD_ON, 2)
    state = _over_speed_state()
    out = ctrl.step(state, _AT_REST, ())
    assert out.stats.infeasible == 1
    assert out.stats.fallbacks == 2  # one QP for all: every vehicle falls back
    assert out.fallback_mask.tolist() == [True, True]
    norms = np.linalg.norm(out.input_mps2, axis=1)
    assert np.all(norms <= _HEAD_ON.max_accel_mps2 * (1.0 + INPUT_BOUND_SLACK))
    # No previous plan to follow (33): braking along -p.
    for i in range(2):
        expected = brake_input(state.stacked()[i], _HEAD_ON)
        np.testing.assert_allclose(out.input_mps2[i], expected, atol=1e-12)


@pytest.mark.parametrize("controller", ["dmpc", "centralized"])
def test_head_on_vehicles_brake_apart_within_the_input_bound(controller: str) -> None:
    ctrl = (
        DmpcController(_HEAD_ON, AdmmParams(), 2)
        if controller == "dmpc"
        else CentralizedController(_HEAD_ON, 2)
    )
    out = ctrl.step(_head_on_state(), _AT_REST, ())
    norms = np.linalg.norm(out.input_mps2, axis=1)
    assert np.all(norms <= _HEAD_ON.max_accel_mps2 * (1.0 + INPUT_BOUND_SLACK))
    # Both decelerate hard along the line between them: the gap closes as slowly as it can.
    assert out.input_mps2[0, 0] < -0.9 * _HEAD_ON.max_accel_mps2
    assert out.input_mps2[1, 0] > 0.9 * _HEAD_ON.max_accel_mps2


@settings(max_examples=150, deadline=None)
@given(
    velocity=st.integers(min_value=2, max_value=3).flatmap(
        lambda m: arrays(np.float64, (m,), elements=st.floats(-10.0, 10.0))
    ),
    max_accel=st.floats(min_value=0.1, max_value=10.0),
    sample_time=st.floats(min_value=0.01, max_value=1.0),
)
def test_brake_input_is_bounded_and_slows_down(
    velocity: np.ndarray, max_accel: float, sample_time: float
) -> None:
    m = velocity.shape[0]
    flock = FlockParams(dim=m, max_accel_mps2=max_accel, sample_time_s=sample_time)
    state = np.concatenate([np.zeros(m), velocity])
    u = brake_input(state, flock)
    assert u.shape == (m,)
    assert np.linalg.norm(u) <= max_accel * (1.0 + 1e-12)
    after = velocity + sample_time * u
    speed = float(np.linalg.norm(velocity))
    assert np.linalg.norm(after) <= speed * (1.0 + 1e-12)
    if speed > 1e-9:
        assert np.linalg.norm(after) < speed  # really decelerates
        assert after @ velocity >= -1e-9 * speed * speed  # never reverses


def test_brake_input_at_rest_is_zero() -> None:
    np.testing.assert_array_equal(brake_input(np.zeros(6), FlockParams(dim=3)), np.zeros(3))


def test_shifted_plan_respects_the_input_bound() -> None:
    ctrl = DmpcController(_LOOSE, AdmmParams(), 4)
    state = _loose_state()
    out = ctrl.step(state, _REFERENCE, ())
    nxt = step_flock(state, out.input_mps2, _LOOSE.sample_time_s)
    traj = reference_trajectory(
        ctrl.model, _REFERENCE.at(_LOOSE.sample_time_s).stacked(), _LOOSE.horizon
    )
    m, ts = _LOOSE.dim, _LOOSE.sample_time_s
    worst = []
    for i, local in enumerate(ctrl.controllers):
        x = nxt.stacked()[i]
        plan, plan_inputs = local.warm_plan(x, traj)
        states = np.vstack([x[None], plan])
        inputs = (states[1:, m:] - states[:-1, m:]) / ts  # p(t+1) = p(t) + T_s u(t)
        worst.append(float(np.max(np.linalg.norm(inputs[:-1], axis=1))))  # s = 0..H-2
        np.testing.assert_allclose(inputs, plan_inputs, atol=1e-9)
    assert max(worst) <= _LOOSE.max_accel_mps2 * (1.0 + 1e-9), worst


# --------------------------------------------------------- (f) Lemma 1 guard


def test_lemma1_tightening_at_the_papers_numbers_is_refused() -> None:
    flock = FlockParams(sample_time_s=0.1, max_accel_mps2=2.0)
    with pytest.raises(ModelError, match="Lemma 1") as info:
        DmpcController(flock, AdmmParams(epsilon=0.1, tightening="lemma1"), 3)
    assert "tightening" in str(info.value)
    assert 'tightening = "none"' in str(info.value)  # says what to do instead


def test_lemma1_tightening_is_applied_when_it_leaves_room() -> None:
    flock = FlockParams(sample_time_s=1.0, max_accel_mps2=2.0, horizon=6)
    ctrl = DmpcController(flock, AdmmParams(epsilon=0.01, tightening="lemma1"), 3)
    bounds = lemma1_bounds(DoubleIntegrator(2, 1.0), 0.01)
    structure = ctrl.controllers[0].structure(2)
    np.testing.assert_allclose(structure.input_bounds_mps2, bounds.input_bounds(2.0, 6))
    assert ctrl.alpha_m == pytest.approx(bounds.alpha_m)
    assert structure.r_sep_m[0] == pytest.approx(flock.r_sep_m - bounds.alpha_m)


def test_malformed_state_is_a_model_error() -> None:
    ctrl = DmpcController(_LOOSE, AdmmParams(), 4)
    with pytest.raises(ModelError):
        ctrl.step(FlockState(_POSITIONS[:3], _VELOCITIES[:3]), _REFERENCE, ())
    bad = _POSITIONS.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ModelError):
        ctrl.step(FlockState(bad, _VELOCITIES), _REFERENCE, ())


# ------------------------------------------------- (g) the paper scenario, closed loop


class _SeparationLost(AssertionError):
    """Two vehicles closer than r_n - α (the only failure the xfail below expects)."""


class _LocalProblemInfeasible(AssertionError):
    """A local problem reported infeasible (the only failure the xfail below expects)."""


def _min_separation(position_m: np.ndarray) -> tuple[float, tuple[int, int]]:
    pairs = itertools.combinations(range(position_m.shape[0]), 2)
    return min((float(np.linalg.norm(position_m[i] - position_m[j])), (i, j)) for i, j in pairs)


@pytest.mark.slow
def test_paper_scenario_keeps_inputs_bounded_and_vehicles_apart() -> None:
    scenario = load_builtin("paper")
    ctrl = DmpcController(scenario.flock, scenario.admm, scenario.initial_state.n)
    floor = scenario.flock.r_sep_m - ctrl.alpha_m
    ubar = scenario.flock.max_accel_mps2

    def check(record: StepRecord) -> None:
        # Inputs: every record, every vehicle (the runner also refuses larger ones).
        assert np.all(np.linalg.norm(record.input_mps2, axis=1) <= ubar * (1 + INPUT_BOUND_SLACK))
        # Stop at the first loss of separation instead of flying on (bounded run time).
        dist, pair = _min_separation(record.position_m)
        if dist < floor:
            raise _SeparationLost(f"k={record.k}: vehicles {pair} {dist:.3f} m < {floor:.3f} m")

    result = run_scenario(scenario, ctrl, steps=30, on_step=check)
    assert len(result.records) == 30
    assert result.metrics.min_separation_m >= floor


def test_an_early_stop_of_12_at_large_rho_leaves_the_flock_loose() -> None:
    # docs/paper-notes.md, "Why a large ρ leaves the flock loose": at ρ = 1000, (12) is
    # met after one or two solves, while the plans are still far from the joint optimum;
    # each vehicle leaves room for the inward move its neighbours announce. Five vehicles
    # of the paper scenario: run to ε = 0.001 the flock packs near r_n, at ε = 0.1 not.
    raw = dict(load_builtin("paper")._raw or {})
    raw["scenario"] = {"name": "five", "steps": 120, "seed": 1}
    raw["vehicles"] = {"random": {"count": 5, "center_m": [0.0, 0.0], "spread_m": 7.0}}
    raw["obstacles"] = []
    base = with_overrides(scenario_from_mapping(raw, "<test>"), rho=1000.0)
    nearest = {}
    tail = {}
    for eps in (0.1, 0.001):
        sc = with_overrides(base, epsilon=eps)
        result = run_scenario(sc, DmpcController(sc.flock, sc.admm, 5))
        assert result.metrics.min_separation_m >= sc.flock.r_sep_m - 0.1  # α(ε) <= 0.1
        p = result.records[-1].position_m
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        np.fill_diagonal(d, np.inf)
        nearest[eps] = d.min(axis=1)
        tail[eps] = result.metrics.tail_tracking_error
    r_n = base.flock.r_sep_m
    assert np.all(nearest[0.1] > r_n + 0.5)  # loose: nobody presses on a neighbour
    assert np.all(nearest[0.001] < r_n + 0.4)  # packed
    assert tail[0.001] < 0.93 * tail[0.1]


def test_a_bounded_structure_cache_gives_the_same_inputs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # While the paper's flock forms, neighbour counts run over 1-9: with room for two
    # member counts, controllers rebuild structures and workspaces (cold) as they need
    # them, and must fly the same inputs as with room for every count.
    scenario = with_overrides(load_builtin("paper"), epsilon=1e-9, max_iterations=3)
    inputs = {}
    counts: dict[int, set[int]] = {}
    for kept in (100, 2):
        monkeypatch.setattr(admm_module, "STRUCTURES_KEPT", kept)
        ctrl = DmpcController(scenario.flock, scenario.admm, scenario.initial_state.n)
        seen: set[int] = set()

        def check(
            record: StepRecord, ctrl: DmpcController = ctrl, seen: set[int] = seen, kept: int = kept
        ) -> None:
            for c in ctrl.controllers:
                assert len(c.cached_member_counts) <= kept
                seen.update(c.cached_member_counts)

        result = run_scenario(scenario, ctrl, steps=25, on_step=check)
        inputs[kept] = np.stack([r.input_mps2 for r in result.records])
        counts[kept] = seen
    assert len(counts[100]) > 4  # the counts did change, so the small cache evicted
    np.testing.assert_allclose(inputs[2], inputs[100], rtol=0, atol=1e-6)


def test_no_infeasible_local_problem_while_the_network_is_unchanged() -> None:
    # With the network unchanged, the shifted plans of the previous step should be a
    # feasible candidate of every P_i (the recursive-feasibility argument, App. C).
    scenario = load_builtin("paper")
    ctrl = DmpcController(scenario.flock, scenario.admm, scenario.initial_state.n)
    first: list[Sequence[tuple[int, ...]]] = []

    def check(record: StepRecord) -> None:
        sets = neighbour_sets(record.position_m, scenario.flock.r_comm_m)
        if not first:
            first.append(sets)
        assert sets == first[0], "precondition: the proximity network must not change"
        if record.stats.infeasible:
            raise _LocalProblemInfeasible(
                f"k={record.k}: {record.stats.infeasible} infeasible local solves, "
                f"fallback vehicles {np.flatnonzero(record.fallback_mask).tolist()}"
            )

    run_scenario(scenario, ctrl, steps=4, on_step=check)


# --- the stop criterion (12): for the flock or per neighbourhood -------------------------


def test_stopping_vehicles_reads_12_per_neighbourhood_or_for_the_flock() -> None:
    path = {0: {1}, 1: {0, 2}, 2: {1, 3}, 3: {2}}  # 0 - 1 - 2 - 3
    residuals = {0: 0.01, 1: 0.02, 2: 0.5, 3: 0.03}
    everyone = set(path)
    # Vehicle 0's neighbourhood {0, 1} is converged; 1 and 3 have 2 as a neighbour.
    assert stopping_vehicles("local", 0.1, everyone, residuals, path) == {0}
    assert stopping_vehicles("global", 0.1, everyone, residuals, path) == set()
    converged = {i: 0.01 for i in path}
    assert stopping_vehicles("local", 0.1, everyone, converged, path) == everyone
    assert stopping_vehicles("global", 0.1, everyone, converged, path) == everyone
    # A vehicle that stopped keeps its last residual; one that failed holds nobody back.
    stopped_3 = {0: 0.01, 1: 0.02, 2: 0.05, 3: 0.5}
    assert stopping_vehicles("local", 0.1, {2}, stopped_3, path) == set()
    failed_3 = {0: 0.01, 1: 0.02, 2: 0.05}
    assert stopping_vehicles("local", 0.1, {1, 2}, failed_3, path) == {1, 2}


def _two_groups() -> tuple[FlockState, Reference]:
    """A pair at rest around the reference and, 60 m away, six vehicles forming."""
    paper = load_builtin("paper")
    near = np.array([[-3.0, 0.0], [3.0, 0.0]])
    far = paper.initial_state.position_m[:6] + np.array([60.0, 0.0])
    q = np.vstack([near, far])
    return FlockState(q, np.zeros_like(q)), Reference(np.zeros(2), np.array([1.0, 1.0]))


def test_local_stop_lets_a_converged_group_stop_while_a_far_group_iterates() -> None:
    paper = load_builtin("paper")
    state, reference = _two_groups()
    assert not set(neighbour_sets(state.position_m, paper.flock.r_comm_m)[0]) - {1}
    counts = {}
    for stop in ("global", "local"):
        # ρ = 1000 and the paper's ε = 0.1: the pair converges in one iteration there.
        admm = AdmmParams(
            **{**_admm_fields(paper.admm), "stop": stop, "rho": 1000.0, "epsilon": 0.1}
        )
        ctrl = DmpcController(paper.flock, admm, state.n)
        out = ctrl.step(state, reference, ())
        counts[stop] = [c.iteration for c in ctrl.controllers]
        assert out.stats.iterations == max(counts[stop])
        assert out.stats.mean_vehicle_iterations == pytest.approx(np.mean(counts[stop]))
        assert out.stats.converged and max(ctrl.last_residuals) <= admm.epsilon
    rounds = max(counts["global"])
    assert rounds > 1  # the far group needs more than one iteration
    assert counts["global"] == [rounds] * state.n  # everyone iterates as long as the slowest
    assert counts["local"][:2] == [1, 1]  # the converged pair stops after one
    assert max(counts["local"][2:]) == rounds  # the far group iterates as before
    assert sum(counts["local"]) < sum(counts["global"])


def _admm_fields(admm: AdmmParams) -> dict[str, object]:
    return {name: getattr(admm, name) for name in AdmmParams.__dataclass_fields__}


def test_a_stopped_neighbours_last_messages_are_final() -> None:
    """After j stops, i sends j nothing, averages j's last plan of i into z_i (23) and
    keeps j's last z_j in its residual of (12)."""
    paper = load_builtin("paper")
    flock = paper.flock
    ctrl = DmpcController(flock, paper.admm, 2)
    ci, cj = ctrl.controllers
    x = np.array([[0.0, 0.0, 1.0, 0.0], [5.5, 0.0, -1.0, 0.0]])  # closing in
    ref = reference_trajectory(ctrl.model, np.array([2.75, 0.0, 0.0, 0.0]), flock.horizon)
    no_obstacles = (np.zeros((0, flock.horizon, 2)), np.zeros(0))
    to_j = ci.announce(0, x[0], ref, (1,))
    to_i = cj.announce(0, x[1], ref, (0,))
    ci.begin_step(ref, to_i, *no_obstacles)
    cj.begin_step(ref, to_j, *no_obstacles)
    of_j, of_i = ci.solve(), cj.solve()  # x_ji by i, x_ij by j
    z_i, z_j = ci.average(of_i), cj.average(of_j)
    ci.update(z_j)
    cj.update(z_i)
    ci.neighbours_stopped([1])  # j stops after iteration 1
    assert ci.solve() == []  # nothing more for j
    assert ci.average([]) == []
    residual = ci.update([])
    plans = ci._plans  # x_ii, x_ji of i's second solve
    z_i_now = (plans[0] + of_i[0].plan) / 2  # (23) with j's last plan of i
    z_j_last = z_j[0].plan
    expected = max(
        float(np.max(np.linalg.norm(plans[0] - z_i_now, axis=1))),
        float(np.max(np.linalg.norm(plans[1] - z_j_last, axis=1))),
    )
    assert residual == pytest.approx(expected, abs=1e-12)
    assert ci.iteration == 2 and cj.iteration == 1
