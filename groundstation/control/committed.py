"""Committed plans: a separation guarantee that does not rest on ADMM's consensus.

The paper keeps flock mates apart through the separation rows of every P_i and argues
(Lemma 1, Theorem 1) that plans which agree to within ε of (12) stay apart after the
first-step relaxation α of (14). Nothing bounds the disagreement after a capped number
of iterations, so the executed steps can come closer than r_n − α. This module adds a
layer beneath ADMM whose guarantee needs no consensus at all (docs/paper-notes.md,
"Separation by committed plans", has the proof):

* Every vehicle *commits* to a plan of H steps that ends at rest: states x(k+1..k+H) from
  x(k), inputs inside ū, speeds inside v̄, p(k+H) = 0; after k+H it stays where it
  stopped. It announces that plan, shifted to the current step (:meth:`CommittedPlan.at`),
  to every vehicle within the *safety range* 2 H T_s v̄ + r_n (:func:`safety_range_m`):
  two vehicles farther apart than that cannot come within r_n before the end of their
  plans, whatever they commit to.
* At each step, after ADMM has produced its nominal inputs (however far from consensus),
  each vehicle i solves one small QP over its own inputs only (:class:`SafetyFilter`):
  stay as close as possible to the nominal inputs (the first one above all) subject to
  the model (3), the input and speed polygons, rest at the end, every static obstacle
  at r_o, and for every vehicle j in range the half-space

      η_ijᵀ (q_i(t) − c_ij(t)) >= r_n / 2,   t = 1..H,

  where c_ij is the midpoint of the two announced plans and η_ij the unit direction from
  j's to i's. Both members of the pair compute the same η and c from the same two
  announcements, and each keeps its own half: the two new plans are at least r_n apart at
  every step, and so are the executed positions, which are the plans' first states.
* The shifted committed plan satisfies every row of the next step's QP (it is on its own
  side of every slab it defines), so the QP stays feasible from step to step in the
  model (3). Where a measured state differs from the plan (a real vehicle), rows the
  shifted plan cannot meet are relaxed to what it achieves, with soft rows for the full
  distance, as in P_i; a QP that fails is a value, and the vehicle then flies its
  committed plan, which its neighbours planned around.
* A vehicle that lacks a fresh announcement from any vehicle in range (a lost or late
  message) commits to nothing new: it flies its committed plan, which the others have.
  A late controller's vehicle does the same. A departed controller's vehicle flies its
  last committed plan to rest; its plan is announced on its behalf.

Pure numerics: no threads, no clocks.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from groundstation.control.geometry import inscribed_polytope
from groundstation.control.model import DoubleIntegrator
from groundstation.control.params import FlockParams
from groundstation.control.problem import QpMatrices, RowKind
from groundstation.control.solver import Backend, flock_workspace
from groundstation.control.types import FloatArray, frozen_array

FIRST_INPUT_WEIGHT = 1e4
"""Weight of ||u(0) − u_nom(0)||² against 1 for each later input: the filter changes the
applied input only where no plan ending at rest keeps the nominal one."""
LATER_INPUT_DECAY = 0.5
"""w_s = this ** s for s >= 1. Over 10 random starts of the paper scenario (ρ = 100,
ε = 0.1) e(k) of the last 20 % was 5.698 with equal weights, 5.571 at 0.5, 5.583 at 0.3,
5.595 at 0.7 (centralized MPC 5.562): with equal weights the committed plans brake early,
and so must every neighbour's."""
UNCHANGED_TOLERANCE_MPS2 = 1e-3
"""A first input within this of the nominal one counts as unchanged: where the nominal
first input is safe, the weight :data:`FIRST_INPUT_WEIGHT` moves it by ~1e-4 m/s² at most
(the later inputs' pull on it)."""
ROW_MARGIN_M = 1e-5
"""Each half and each obstacle row asks this much more than r/2 and r_o, so that what
the solver's tolerance (1e-7 on rows) leaves never shows as a dip below r_n or r_o."""
_DAQP_EQUALITY = 5  # DAQP's sense flag of an equality row
_INFINITY = 1e30
_PRIMAL_TOL = 1e-7  # m: rows (distances, speeds) hold to this
_PRUNE_MARGIN_M = 1e-3  # rows kept a little beyond the deviation bound
_PLAN_TOLERANCE_M = 1e-6  # a shifted commitment within this of a row meets it
_PRUNE_MARGIN_MPS = 1e-3  # speed rows kept a little beyond the bound of the inputs' reach
_NONE = np.zeros(0, dtype=bool)
_SEPARATION = np.int8(RowKind.SEPARATION)  # RowKind.OBSTACLE is the next one
assert RowKind.OBSTACLE == RowKind.SEPARATION + 1
_NONE.setflags(write=False)


def safety_range_m(flock: FlockParams) -> float:
    """2 H T_s v̄ + r_n: vehicles farther apart cannot meet within their committed plans.

    A plan of H steps moves a vehicle at most H T_s v̄ (every speed of the plan is inside
    v̄, and (3) integrates positions with the mean of two consecutive speeds); after H it
    is at rest. This is Assumption 2's range with H for H + 1 (the plan's own length).
    """
    return 2.0 * flock.horizon * flock.sample_time_s * flock.max_speed_mps + flock.r_sep_m


@dataclass(frozen=True, slots=True)
class CommittedPlan:
    """A plan a vehicle committed to at step ``k``, ending at rest.

    Attributes:
        k: The step it was committed at (its states start at k + 1).
        states: (H, 2m) x(k+1..k+H).
        inputs: (H, m) u(k..k+H−1).
    """

    k: int
    states: FloatArray
    inputs: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "states", frozen_array(self.states))
        object.__setattr__(self, "inputs", frozen_array(self.inputs))

    @property
    def horizon(self) -> int:
        """H."""
        return int(self.states.shape[0])

    def at(self, k: int) -> CommittedPlan:
        """The same plan seen from step ``k`` >= ``self.k``: the steps already flown dropped,
        the rest (zero input, the last state) appended."""
        shift = k - self.k
        if shift < 0:
            raise ValueError(f"plan of step {self.k} cannot be seen from step {k}")
        if shift == 0:
            return self
        h = self.horizon
        keep = max(0, h - shift)
        rest = self.states[-1].copy()
        m = self.inputs.shape[1]
        rest[m:] = 0.0
        states = np.vstack([self.states[h - keep :], np.tile(rest, (h - keep, 1))])
        inputs = np.vstack([self.inputs[h - keep :], np.zeros((h - keep, m))])
        return CommittedPlan(k, states, inputs)

    @property
    def next_input(self) -> FloatArray:
        """u(k) of the plan: what its vehicle applies when it commits to nothing new."""
        return self.inputs[0]

    @property
    def positions_m(self) -> FloatArray:
        """(H, m) positions q(k+1..k+H)."""
        return self.states[:, : self.inputs.shape[1]]


def rollout(model: DoubleIntegrator, x0: FloatArray, inputs: FloatArray) -> FloatArray:
    """States (H, 2m) of (3) from ``x0`` under ``inputs`` (H, m)."""
    m, ts = model.dim, model.sample_time_s
    out = np.empty((inputs.shape[0], 2 * m))
    q = np.array(x0[:m], dtype=float)
    p = np.array(x0[m:], dtype=float)
    for s, u in enumerate(np.asarray(inputs, dtype=float)):
        q = q + ts * p + 0.5 * ts * ts * u  # (3)
        p = p + ts * u
        out[s, :m] = q
        out[s, m:] = p
    return out


def braking_plan(k: int, x0: FloatArray, flock: FlockParams) -> CommittedPlan:
    """Brake along −p inside the input polygon until at rest, then stay: the plan a vehicle
    commits to before it has any (it ends at rest if ū H T_s allows it)."""
    model = DoubleIntegrator(flock.dim, flock.sample_time_s)
    poly = inscribed_polytope(flock.dim, flock.polygon_sides)
    umax = poly.offset * flock.max_accel_mps2
    m, ts = flock.dim, flock.sample_time_s
    p = np.array(x0[m:], dtype=float)
    inputs = np.zeros((flock.horizon, m))
    for s in range(flock.horizon):
        speed = float(np.linalg.norm(p))
        if speed < 1e-12:
            break
        u = -p / speed * min(umax, speed / ts)
        inputs[s] = u
        p = p + ts * u
    return CommittedPlan(k, rollout(model, x0, inputs), inputs)


@dataclass(frozen=True, slots=True)
class FilterResult:
    """What the safety filter made of one vehicle's nominal inputs.

    Attributes:
        plan: The plan committed now (its first input is the one to apply).
        changed: The first input differs from the nominal one.
        fallback: The filter's QP failed (or the vehicle lacked a fresh plan of a vehicle
            in range) and the vehicle flies its previous commitment.
        relaxed: Rows were relaxed to what the shifted commitment achieves (the measured
            state left the plan, or a moving obstacle closes in on a plan at rest).
        half_slack_m: (j,) per vehicle in range, how much farther than r_n/2 from the
            pair's midpoint the new plan's first position is (its share of the pair's
            margin beyond r_n at the executed step); inf for none.
        solve_ms: Time in the QP solver.
    """

    plan: CommittedPlan
    changed: bool
    fallback: bool
    relaxed: bool
    half_slack_m: FloatArray
    solve_ms: float


@dataclass(frozen=True, slots=True)
class _FilterRows:
    """What the filter's QP keeps from step to step (read-only arrays).

    Attributes:
        weights: (H m,) w_s of each input entry.
        hessian: (H m, H m) diag(2 w).
        a_eq: (m, H m) p(H)'s rows (Γ_p at H).
        speed_rows: (S, H m) n·Γ_p(t) of the speed polygon, t = 1..H−1.
        speed_x0: (S, 2m) n·Φ_p(t) (n·p(0) for the double integrator).
        speed_limit: The speed polygon's bound v̄ · offset.
        speed_ahead: (S,) t T_s ū: how far inputs inside ū move n·p in t steps.
        speed_behind: (S,) (H − t) T_s ū: how fast a plan at rest at H can be at t.
        input_rows: (H k, H m) the input polygon on each step.
        input_limit: The input polygon's bound ū · offset.
        gamma_q_flat: (H m, H m) Γ_q stacked.
        position_weights_neg: (H, H) −c_t(s), where Γ_q at t is c_t ⊗ I.
        deviation: (H,) D(t) = ū (t T_s)².
    """

    weights: FloatArray
    hessian: FloatArray
    a_eq: FloatArray
    speed_rows: FloatArray
    speed_x0: FloatArray
    speed_limit: float
    speed_ahead: FloatArray
    speed_behind: FloatArray
    input_rows: FloatArray
    input_limit: float
    gamma_q_flat: FloatArray
    position_weights_neg: FloatArray
    deviation: FloatArray

    def arrays(self) -> tuple[np.ndarray, ...]:
        """Every array attribute."""
        return tuple(
            getattr(self, name)
            for name in self.__slots__
            if isinstance(getattr(self, name), np.ndarray)
        )


@dataclass(frozen=True, slots=True)
class _CouplingRows:
    """The filter's coupling rows of one step: −ηᵀS_qΓ_t U <= upper.

    Attributes:
        rows: (k, H m) the hard rows.
        upper: (k,) their bounds (relaxed where the shifted commitment falls short).
        kinds: (k,) RowKind.SEPARATION or OBSTACLE.
        short: (k,) rows relaxed, each with a soft row for the full distance.
        n_short: How many.
        soft_upper: (n_short,) the soft rows' bounds.
    """

    rows: FloatArray
    upper: FloatArray
    kinds: np.ndarray
    short: np.ndarray
    n_short: int
    soft_upper: FloatArray


@dataclass(frozen=True, slots=True)
class _Stacked:
    """[A_eq; C] and [b_eq; c_upper] of a filter QP in one array each, as DAQP takes them."""

    rows: FloatArray
    bounds: FloatArray


class SafetyFilter:
    """Vehicle i's filter: nominal inputs in, a committed plan that keeps its half out.

    Its cost is Σ_s w_s ||u(s) − u_nom(s)||² with w_0 = :data:`FIRST_INPUT_WEIGHT` and
    w_s = :data:`LATER_INPUT_DECAY` ** s after: the applied input moves only where no plan
    ending at rest keeps the nominal one, and the plan follows the nominal one as long as
    it can and brakes late (a committed plan that brakes early makes every neighbour's
    half brake early too). Solved by DAQP on all rows at once (30 variables and a few
    hundred rows at the paper's shape: a fraction of a millisecond); a QP with soft rows
    (relaxed rows, see the module docstring) goes to a :class:`QpWorkspace`, whose exact
    penalty DAQP's own soft rows do not have.

    Args:
        flock: Model, limits and radii.
        r_sep_m: Separation to keep between committed plans (r_n, or more).
        backend: QP backend of the workspace for QPs with soft rows.
    """

    def __init__(self, flock: FlockParams, r_sep_m: float, backend: Backend = "daqp") -> None:
        self._flock = flock
        self._model = DoubleIntegrator(flock.dim, flock.sample_time_s)
        self._r_sep = float(r_sep_m)
        self._workspace = flock_workspace(backend, flock.r_sep_m)

    @cached_property
    def _maps(
        self,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """(Φ, Γ), and both split into position and velocity rows per step:
        Γ_q, Γ_p (H, m, H m) and Φ_q, Φ_p (H, m, 2m)."""
        h, m = self._flock.horizon, self._flock.dim
        phi, gamma = self._model.prediction(h)
        g3 = gamma.reshape(h, 2 * m, h * m)
        p3 = phi.reshape(h, 2 * m, 2 * m)
        return phi, gamma, g3[:, :m].copy(), g3[:, m:].copy(), p3[:, :m].copy(), p3[:, m:].copy()

    def states(self, x0: FloatArray, inputs: FloatArray) -> FloatArray:
        """(H, 2m) states of (3) from ``x0`` under ``inputs`` (H, m)."""
        phi, gamma = self._maps[:2]
        return (phi @ x0 + gamma @ np.ravel(inputs)).reshape(self._flock.horizon, -1)

    @cached_property
    def _fixed(self) -> _FilterRows:
        """The rows and weights that do not change from step to step."""
        f, h, m = self._flock, self._flock.horizon, self._flock.dim
        weights = np.repeat(LATER_INPUT_DECAY ** np.arange(h), m)
        weights[:m] = FIRST_INPUT_WEIGHT
        poly = inscribed_polytope(m, f.polygon_sides)
        k = poly.normals.shape[0]
        _, _, gamma_q, gamma_p, _, phi_p = self._maps
        # speeds p(1..H−1) inside v̄ (p(H) = 0 is an equality), inputs u(0..H−1) inside ū
        speed_rows = np.einsum("km,tmv->tkv", poly.normals, gamma_p[: h - 1]).reshape(-1, h * m)
        speed_x0 = np.einsum("km,tmx->tkx", poly.normals, phi_p[: h - 1]).reshape(-1, 2 * m)
        input_rows = np.zeros((h * k, h * m))
        for s in range(h):
            input_rows[s * k : (s + 1) * k, s * m : (s + 1) * m] = poly.normals
        # What bounds the speed rows' n·p(t) for every plan with inputs inside ū that ends
        # at rest: n·p(0) + t T_s ū ahead, (H − t) T_s ū back from p(H) = 0.
        t = np.repeat(np.arange(1, h), k).astype(float)
        reach = f.sample_time_s * f.max_accel_mps2
        tt = f.sample_time_s * np.arange(1, h + 1)
        # (3): q(t) = Φ_q x0 + Σ_s c_t(s) u(s), c_t(s) = (t − s − ½) T_s² for s < t: the
        # position rows of Γ are c_t ⊗ I, so a row ηᵀS_qΓ_t is c_t ⊗ ηᵀ.
        weights_q = gamma_q[:, 0, ::m].copy()  # (H, H) c_t(s)
        if not np.array_equal(np.kron(weights_q, np.eye(m)), gamma_q.reshape(h * m, h * m)):
            raise AssertionError("the position rows of (3) are not c_t ⊗ I")
        rows = _FilterRows(
            weights=weights,
            hessian=np.diag(2.0 * weights),
            a_eq=gamma_p[h - 1],
            speed_rows=speed_rows,
            speed_x0=speed_x0,
            speed_limit=poly.offset * f.max_speed_mps,
            speed_ahead=t * reach,
            speed_behind=(h - t) * reach,
            input_rows=input_rows,
            input_limit=poly.offset * f.max_accel_mps2,
            gamma_q_flat=gamma_q.reshape(h * m, h * m),
            position_weights_neg=-weights_q,
            deviation=f.max_accel_mps2 * tt * tt,
        )
        for arr in rows.arrays():
            if arr is not rows.hessian:  # DAQP takes H as a writable buffer
                arr.setflags(write=False)
        return rows

    def build(
        self,
        x0: FloatArray,
        nominal_inputs: FloatArray,
        own: CommittedPlan,
        others_m: FloatArray,
        obstacle_position_m: FloatArray,
        obstacle_radius_m: FloatArray,
    ) -> tuple[QpMatrices, FloatArray]:
        """The filter's QP (u(0) free) and the warm inputs (the shifted commitment).

        The equality rows are the rest at the end, p(H) = 0. Rows the warm inputs miss
        from ``x0`` (by more than solver tolerance) are relaxed to what they achieve,
        with a soft row for the full distance (``QpMatrices.soft``). Rows that no plan of
        the QP can violate are left out (an exact pruning, docs/paper-notes.md,
        "Rows the filter leaves out"): speed rows that the inputs' bound ū cannot reach
        from p(0) nor back from rest at H, and coupling rows whose shifted commitment
        clears them by more than the deviation bound D(t) = ū (t T_s)², how far two
        plans from the same state with inputs inside ū can be apart at t.

        Args:
            x0: (2m,) measured state.
            nominal_inputs: (H, m) what ADMM would apply, u(k..k+H−1).
            own: The vehicle's commitment, seen from this step (announced as such).
            others_m: (j, H, m) the announced positions of the vehicles in range.
            obstacle_position_m: (n_o, H, m) obstacle positions at t = 1..H (17).
            obstacle_radius_m: (n_o,) r_o of each.
        """
        qp, warm, _ = self._build(
            x0, nominal_inputs, own, others_m, obstacle_position_m, obstacle_radius_m
        )
        return qp, warm

    def _build(
        self,
        x0: FloatArray,
        nominal_inputs: FloatArray,
        own: CommittedPlan,
        others_m: FloatArray,
        obstacle_position_m: FloatArray,
        obstacle_radius_m: FloatArray,
    ) -> tuple[QpMatrices, FloatArray, _Stacked]:
        """:meth:`build`, and every row with its bounds stacked as DAQP takes them
        ([A_eq; C] and [b_eq; c_upper], of which the QP's arrays are views)."""
        h, m = self._flock.horizon, self._flock.dim
        fx = self._fixed
        _, _, _, _, phi_q, phi_p = self._maps
        g = -2.0 * fx.weights * np.ravel(nominal_inputs)
        warm_inputs = np.asarray(own.inputs, dtype=float)
        # Speed rows: n·p(t) <= v̄' with n·p(t) <= min(n·p(0) + t T_s ū, (H − t) T_s ū).
        speed_p0 = fx.speed_x0 @ x0  # n·p(0) of every speed row
        keep = np.minimum(speed_p0 + fx.speed_ahead, fx.speed_behind) > (
            fx.speed_limit - _PRUNE_MARGIN_MPS
        )
        n_speed = int(np.count_nonzero(keep))
        free_q = phi_q @ x0  # (H, m) input-free positions
        warm_q = free_q + (fx.gamma_q_flat @ np.ravel(warm_inputs)).reshape(h, m)
        mine = own.positions_m
        # Half-spaces against the midpoints of the announced plans (r_n / 2 each side),
        # then the obstacles (16) about the own announced plan (r_o).
        n_mates, n_obs = others_m.shape[0], obstacle_position_m.shape[0]
        coupling = None
        if n_mates or n_obs:
            coupling = self._coupling(
                mine, warm_q, free_q, others_m, obstacle_position_m, obstacle_radius_m
            )
        n_rows, n_short = 0, 0
        if coupling is not None:
            n_rows, n_short = coupling.rows.shape[0], coupling.n_short
        ne, n_in = m, fx.input_rows.shape[0]
        total = ne + n_speed + n_in + n_rows + n_short
        a = np.empty((total, h * m))
        bounds = np.empty(total)
        kinds = np.empty(total - ne, dtype=np.int8)
        a[:ne] = fx.a_eq
        bounds[:ne] = -(phi_p[h - 1] @ x0)  # rest at the end: p(H) = Φ_p x0 + Γ_p U = 0
        at = ne
        if n_speed:
            a[at : at + n_speed] = fx.speed_rows[keep]
            bounds[at : at + n_speed] = fx.speed_limit - speed_p0[keep]
            at += n_speed
        a[at : at + n_in] = fx.input_rows
        bounds[at : at + n_in] = fx.input_limit
        kinds[:n_speed] = RowKind.VELOCITY
        kinds[n_speed : n_speed + n_in] = RowKind.INPUT
        at += n_in
        soft = np.zeros(total - ne, dtype=bool)
        if coupling is not None:
            a[at : at + n_rows] = coupling.rows
            bounds[at : at + n_rows] = coupling.upper
            kinds[at - ne : at - ne + n_rows] = coupling.kinds
            if n_short:
                short = coupling.short
                a[at + n_rows :] = coupling.rows[short]
                bounds[at + n_rows :] = coupling.soft_upper
                kinds[at - ne + n_rows :] = coupling.kinds[short]
                soft[at - ne + n_rows :] = True
        qp = QpMatrices(
            fx.hessian,
            g,
            a[:ne],
            bounds[:ne],
            a[ne:],
            bounds[ne:],
            kinds,
            soft if n_short else _NONE,
        )
        return qp, warm_inputs, _Stacked(a, bounds)

    def _coupling(
        self,
        mine: FloatArray,
        warm_q: FloatArray,
        free_q: FloatArray,
        others_m: FloatArray,
        obstacle_position_m: FloatArray,
        obstacle_radius_m: FloatArray,
    ) -> _CouplingRows | None:
        """The half-space rows of the pairs, then the obstacles' rows, after pruning."""
        fx = self._fixed
        n_mates = others_m.shape[0]
        if obstacle_position_m.shape[0]:
            points = np.concatenate([0.5 * (mine[None] + others_m), obstacle_position_m])
            radii = np.concatenate(
                [
                    np.full(n_mates, 0.5 * self._r_sep + ROW_MARGIN_M),
                    np.asarray(obstacle_radius_m, dtype=float) + ROW_MARGIN_M,
                ]
            )
        else:
            points = 0.5 * (mine[None] + others_m)
            radii = np.full(n_mates, 0.5 * self._r_sep + ROW_MARGIN_M)
        eta = _unit(mine[None] - points, fallback=lambda: warm_q[None] - points)  # (G, H, m)
        if obstacle_position_m.shape[0] and np.any(
            obstacle_position_m[:, -1] != obstacle_position_m[:, 0]
        ):
            eta[n_mates:, -1] = _beside_ray(
                mine[-1], obstacle_position_m, eta[n_mates:, -1], self._flock.sample_time_s
            )
        achieved = np.einsum("gtm,gtm->gt", eta, warm_q[None] - points)
        clear = achieved - radii[:, None]
        g_idx, t_idx = np.nonzero(clear < fx.deviation[None] + _PRUNE_MARGIN_M)
        if g_idx.size == 0:
            return None
        e = eta[g_idx, t_idx]  # (k, m)
        # −ηᵀS_qΓ_t U <= const − r, and S_qΓ_t = c_t ⊗ I (see _FilterRows.position_weights)
        rows = (fx.position_weights_neg[t_idx][:, :, None] * e[:, None, :]).reshape(e.shape[0], -1)
        const = np.einsum("km,km->k", e, free_q[t_idx] - points[g_idx, t_idx])
        r_k = radii[g_idx]
        kind = (g_idx >= n_mates).astype(np.int8)  # 0 pair, 1 obstacle
        kind += _SEPARATION
        # As in P_i: where the shifted commitment falls short (by more than solver
        # tolerance), the hard row asks 1 mm less than it achieves, a soft row the rest.
        short = clear[g_idx, t_idx] < -_PLAN_TOLERANCE_M
        if not short.any():
            return _CouplingRows(rows, const - r_k, kind, short, 0, const[:0])
        r_hard = np.where(short, achieved[g_idx, t_idx] - 1e-3, r_k)
        n_short = int(np.count_nonzero(short))
        return _CouplingRows(rows, const - r_hard, kind, short, n_short, (const - r_k)[short])

    def solve(
        self,
        k: int,
        x0: FloatArray,
        nominal_inputs: FloatArray,
        own: CommittedPlan,
        others_m: FloatArray,
        obstacle_position_m: FloatArray,
        obstacle_radius_m: FloatArray,
    ) -> FilterResult:
        """Commit to the plan nearest the nominal inputs that keeps this vehicle's halves.

        Args: as :meth:`build`; ``k`` is the current step, ``own`` seen from it.
        """
        x0 = np.asarray(x0, dtype=float)
        nominal = np.asarray(nominal_inputs, dtype=float)
        qp, warm, stacked = self._build(
            x0, nominal, own, others_m, obstacle_position_m, obstacle_radius_m
        )
        relaxed = bool(qp.soft.any())
        start = time.perf_counter()
        if relaxed:
            sol = self._workspace.solve(qp, hint=warm.reshape(-1))
            u = sol.u if sol.solved else None
            changed = True
        else:
            u, changed = self._solve_direct(qp, stacked, nominal)
        solve_ms = 1e3 * (time.perf_counter() - start)
        n_mates = others_m.shape[0]
        if u is None:
            return FilterResult(own, True, True, relaxed, np.full(n_mates, -math.inf), solve_ms)
        m = self._flock.dim
        inputs = u.reshape(self._flock.horizon, m)
        # The polygons hold to the solver's tolerance: bring a vertex that lies a hair
        # outside ū back onto it (the plan is rolled out from the inputs applied).
        norms = np.linalg.norm(inputs, axis=1)
        over = norms > self._flock.max_accel_mps2
        if over.any():
            inputs[over] *= (self._flock.max_accel_mps2 / norms[over])[:, None]
        states = self.states(x0, inputs)
        states.setflags(write=False)
        inputs.setflags(write=False)
        plan = CommittedPlan(k, states, inputs)
        slack = half_slack(states[0, :m], own, others_m, self._r_sep)
        slack.setflags(write=False)
        return FilterResult(plan, changed, False, relaxed, slack, solve_ms)

    def _solve_direct(
        self, qp: QpMatrices, stacked: _Stacked, nominal: FloatArray
    ) -> tuple[FloatArray | None, bool]:
        """(inputs, whether u(0) moved) by DAQP on every row; (None, True) if infeasible."""
        import daqp

        ne = qp.a_eq.shape[0]
        upper = stacked.bounds
        lower = np.full(upper.size, -_INFINITY)
        lower[:ne] = qp.b_eq
        sense = np.zeros(upper.size, dtype=np.int32)
        sense[:ne] = _DAQP_EQUALITY
        x, _, flag, _ = daqp.solve(
            qp.h, qp.g, stacked.rows, upper, lower, sense, primal_tol=_PRIMAL_TOL
        )
        if flag != 1:
            return None, True
        u = np.asarray(x, dtype=float)
        m = self._flock.dim
        du = u[:m] - nominal[0]
        return u, math.sqrt(float(du @ du)) > UNCHANGED_TOLERANCE_MPS2


def _beside_ray(
    rest_m: FloatArray, obstacle_position_m: FloatArray, eta_m: FloatArray, sample_time_s: float
) -> FloatArray:
    """The directions of the terminal obstacle rows: away from each moving obstacle's ray.

    A plan is at rest from t = H on, at ``rest_m``; an obstacle moving at constant velocity
    (17) sweeps the ray from its position at H onwards. Where the rest point lies ahead on
    that ray, the row keeps it r_o off the ray's line (η ⊥ the obstacle's velocity,
    toward the rest point): then it stays r_o from the obstacle for ever, and the shifted
    plan meets the same row at the next step (the ray only shortens). Behind the
    obstacle, or for a static one, the row is the usual one (``eta_m``), which the
    obstacle's motion only loosens.

    Args:
        rest_m: (m,) the own announced plan's position at t = H.
        obstacle_position_m: (n_o, H, m) predicted obstacle positions.
        eta_m: (n_o, m) the usual unit directions at t = H.
        sample_time_s: T_s.
    """
    out = np.array(eta_m, dtype=float)
    if obstacle_position_m.shape[1] < 2:
        return out
    velocity = (obstacle_position_m[:, -1] - obstacle_position_m[:, -2]) / sample_time_s
    speed = np.sqrt(np.einsum("om,om->o", velocity, velocity))
    for o in np.flatnonzero(speed > 1e-9):
        along = velocity[o] / speed[o]
        rel = rest_m - obstacle_position_m[o, -1]
        if float(along @ rel) < 0.0:
            continue  # behind: the obstacle moves away
        perp = rel - (along @ rel) * along
        norm = float(np.linalg.norm(perp))
        if norm < 1e-9:  # on the line: either side, one fixed choice
            perp = np.zeros_like(along)
            perp[0], perp[1] = -along[1], along[0]
            if float(np.linalg.norm(perp)) < 1e-9:
                perp[0] = 1.0
            norm = float(np.linalg.norm(perp))
        out[o] = perp / norm
    return out


def half_slack(
    first_position_m: FloatArray, own: CommittedPlan, others_m: FloatArray, r_sep_m: float
) -> FloatArray:
    """(j,) how much farther than r/2 from each pair's midpoint ``first_position_m`` is, along
    the pair's η at t = 1 (the announced plans ``own`` and ``others_m`` (j, H, m) define both).
    """
    if others_m.shape[0] == 0:
        return np.zeros(0)
    mine = own.positions_m[0]
    mids = 0.5 * (mine + others_m[:, 0])
    eta = _unit(mine[None] - others_m[:, 0], fallback=lambda: first_position_m[None] - mids)
    return np.einsum("jm,jm->j", eta, first_position_m[None] - mids) - 0.5 * r_sep_m


def separation_bound(
    half_slacks: Mapping[int, Sequence[tuple[int, float]]] | Sequence[Sequence[tuple[int, float]]],
    r_sep_m: float,
) -> float:
    """min over pairs (i, j) that both report of r + s_ij + s_ji: the distance the safety
    filter guarantees at the executed step (inf without such pairs).

    Args:
        half_slacks: Per vehicle i (a mapping by vehicle, or a sequence indexed by it),
            (j, s_ij) for each vehicle j in its range.
        r_sep_m: The separation the halves keep (r_n).
    """
    items = half_slacks.items() if isinstance(half_slacks, Mapping) else enumerate(half_slacks)
    slack = {(i, j): s for i, pairs in items for j, s in pairs}
    bound = math.inf
    for (i, j), s in slack.items():
        other = slack.get((j, i))
        if i < j and other is not None:
            bound = min(bound, r_sep_m + s + other)
    return bound


def _unit(diff: np.ndarray, *, fallback: Callable[[], np.ndarray]) -> np.ndarray:
    """Unit vectors of ``diff`` along the last axis; (near) zero ones from ``fallback()``
    (computed only then), else the x axis."""
    norm = np.sqrt(np.einsum("...m,...m->...", diff, diff))[..., None]
    if norm.min(initial=np.inf) > 1e-9:
        return diff / norm
    fb = np.broadcast_to(fallback(), diff.shape)
    fb_norm = np.linalg.norm(fb, axis=-1, keepdims=True)
    axis = np.zeros(diff.shape)
    axis[..., 0] = 1.0
    fb_unit = np.where(fb_norm > 1e-9, fb / np.maximum(fb_norm, 1e-300), axis)
    return np.where(norm > 1e-9, diff / np.maximum(norm, 1e-300), fb_unit)


def in_range(
    position_m: FloatArray, range_m: float, members: Sequence[int] | None = None
) -> list[list[int]]:
    """Per vehicle, the others within ``range_m`` (sorted), among ``members`` if given."""
    pos = np.asarray(position_m, dtype=float)
    idx = np.arange(pos.shape[0]) if members is None else np.asarray(members)
    d = np.linalg.norm(pos[:, None, :] - pos[None, idx, :], axis=2)
    out = []
    for i in range(pos.shape[0]):
        near = [int(j) for j, dist in zip(idx, d[i], strict=True) if j != i and dist < range_m]
        out.append(sorted(near))
    return out


__all__ = [
    "CommittedPlan",
    "FilterResult",
    "SafetyFilter",
    "braking_plan",
    "half_slack",
    "in_range",
    "rollout",
    "safety_range_m",
    "separation_bound",
]
