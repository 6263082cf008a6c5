"""Local DMPC problem P_i (Problem 2) and the centralized Problem 1 as plain matrices.

Pure functions only: nothing here keeps state or calls a solver. The QP is written
in the inputs (condensed): the decision vector stacks the input sequences of the
members of the problem, U = [U_0; U_1; …], U_l = [u_l(0); …; u_l(H-1)], and

    minimise ½ Uᵀ H U + gᵀ U   s.t.   A_eq U = b_eq,   C U <= c_upper.

For P_i the members are (i, N_i…) with weights L_i = diag(n-1, 1, …, 1); Problem 1
is the same structure with every vehicle a member, unit weights, ρ = 0 and every
pair of vehicles coupled.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from functools import cached_property

import numpy as np

from groundstation.control.geometry import InscribedPolytope, inscribed_polytope
from groundstation.control.model import DoubleIntegrator, TerminalDesign
from groundstation.control.types import FloatArray, frozen_array

_PLAN_TOLERANCE_M = 1e-6  # a plan within this of a bound meets it (solver tolerance)


class RowKind(IntEnum):
    """What an inequality row of :class:`QpMatrices` encodes."""

    VELOCITY = 0  # (7d) inscribed polygon of ||p|| <= v̄
    INPUT = 1  # (7e)/(13) inscribed polygon of ||u|| <= ū(t)
    SEPARATION = 2  # (6) linearised flock-mate separation
    OBSTACLE = 3  # (16) linearised obstacle avoidance


@dataclass(frozen=True, slots=True)
class QpMatrices:
    """A convex QP ½UᵀHU + gᵀU, A_eq U = b_eq, C U <= c_upper.

    Attributes:
        h: (nv, nv) symmetric positive-definite Hessian.
        g: (nv,) linear term.
        a_eq: (ne, nv) equality matrix (terminal inputs (7f)).
        b_eq: (ne,) equality right-hand side.
        c: (ni, nv) inequality matrix.
        c_upper: (ni,) inequality right-hand side.
        row_kind: (ni,) :class:`RowKind` of every inequality row.
        soft: (ni,) rows the solver may violate at a (quadratic) penalty; empty = none.
    """

    h: FloatArray
    g: FloatArray
    a_eq: FloatArray
    b_eq: FloatArray
    c: FloatArray
    c_upper: FloatArray
    row_kind: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))
    soft: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    @property
    def nv(self) -> int:
        """Number of variables."""
        return int(self.h.shape[0])


@dataclass(frozen=True)
class ProblemStructure:
    """Everything about a local problem that is fixed while its neighbourhood is.

    Attributes:
        model: The vehicle model (3).
        terminal: Terminal controller and weight (App. A).
        horizon: H.
        weights: (d,) cost weight of each member (L_i's diagonal).
        rho: ADMM penalty ρ of (10); 0 for Problem 1.
        pairs: Member index pairs (a, b) with a separation constraint (6).
        max_speed_mps: v̄.
        input_bounds_mps2: (H,) bound on ||u(s)||, s = 0..H-1 ((13) with tightening).
        r_sep_m: (H,) separation required at t = 1..H (r_n, or r_n - α at t = 1 by (14)).
        polygon_sides: Sides of the inscribed polygons.
        split_separation: Split each linearised separation at the midpoint of the two
            linearisation plans into one half-space per vehicle, r/2 on either side
            (implies (6); keeps executed steps apart without consensus, see
            docs/paper-notes.md). False: the coupled half-space ηᵀ(q_a - q_b) >= r.
        own_half: With the coupled half-space, also keep the first member of each pair
            (the controller's own vehicle) on its half of the split.
        relax_from_step: At predicted steps t >= this, bound the separation and
            obstacle rows hard only by what the linearisation plan achieves where that is
            less than required, and ask for the full distance with a soft row
            (docs/paper-notes.md). 1 makes the warm plan a feasible point; H relaxes only
            the terminal step, where κ pulls every plan to the common reference.
    """

    model: DoubleIntegrator
    terminal: TerminalDesign
    horizon: int
    weights: tuple[float, ...]
    rho: float
    pairs: tuple[tuple[int, int], ...]
    max_speed_mps: float
    input_bounds_mps2: tuple[float, ...]
    r_sep_m: tuple[float, ...]
    polygon_sides: int
    split_separation: bool = False
    own_half: bool = False
    relax_from_step: int = 1_000_000

    @property
    def members(self) -> int:
        """d, the number of vehicles in the problem."""
        return len(self.weights)

    @property
    def nu(self) -> int:
        """Variables per member, H·m."""
        return self.horizon * self.model.dim

    @property
    def nv(self) -> int:
        """Total variables d·H·m."""
        return self.members * self.nu

    @cached_property
    def condensed(self) -> tuple[FloatArray, FloatArray]:
        """(Φ, Γ) of the condensed prediction, see :meth:`DoubleIntegrator.prediction`."""
        return self.model.prediction(self.horizon)

    @cached_property
    def polytope(self) -> InscribedPolytope:
        """Inner polytope of the unit ball used for (7d) and (7e)."""
        return inscribed_polytope(self.model.dim, self.polygon_sides)

    @cached_property
    def _selectors(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Γ and Φ split into position/velocity rows per step: (H, m, H·m) and (H, m, 2m)."""
        phi, gamma = self.condensed
        m, h = self.model.dim, self.horizon
        g3 = gamma.reshape(h, 2 * m, h * m)
        p3 = phi.reshape(h, 2 * m, 2 * m)
        return (
            frozen_array(g3[:, :m]),
            frozen_array(g3[:, m:]),
            frozen_array(p3[:, :m]),
            frozen_array(p3[:, m:]),
        )

    @cached_property
    def stage_weight_blocks(self) -> tuple[FloatArray, FloatArray]:
        """(Q̄, R̄): blkdiag(Q, …, Q, P) over t = 1..H and blkdiag(R, …, R, 0) over s."""
        m, h = self.model.dim, self.horizon
        qbar = np.zeros((h * 2 * m, h * 2 * m))
        rbar = np.zeros((h * m, h * m))
        for t in range(h):
            w = self.terminal.p if t == h - 1 else self.terminal.q
            qbar[t * 2 * m : (t + 1) * 2 * m, t * 2 * m : (t + 1) * 2 * m] = w
            if t < h - 1:  # (5): inputs u(k+t-1), t = 1..H-1; the terminal input is κ
                rbar[t * m : (t + 1) * m, t * m : (t + 1) * m] = self.terminal.r
        return frozen_array(qbar), frozen_array(rbar)

    @cached_property
    def hessian(self) -> FloatArray:
        """H of the augmented cost (10), block diagonal over members."""
        _, gamma = self.condensed
        qbar, rbar = self.stage_weight_blocks
        tracking = gamma.T @ qbar @ gamma + rbar
        consensus = gamma.T @ gamma
        h = np.zeros((self.nv, self.nv))
        for a, w in enumerate(self.weights):
            block = 2.0 * w * tracking + self.rho * consensus
            h[a * self.nu : (a + 1) * self.nu, a * self.nu : (a + 1) * self.nu] = block
        return frozen_array(0.5 * (h + h.T))

    @cached_property
    def _input_rows(self) -> tuple[FloatArray, FloatArray]:
        """Rows and bounds of the input polygons for one member (7e), s = 0..H-2."""
        m, h = self.model.dim, self.horizon
        poly = self.polytope
        k = poly.normals.shape[0]
        rows = np.zeros(((h - 1) * k, h * m))
        upper = np.zeros((h - 1) * k)
        for s in range(h - 1):
            rows[s * k : (s + 1) * k, s * m : (s + 1) * m] = poly.normals
            upper[s * k : (s + 1) * k] = poly.offset * self.input_bounds_mps2[s]
        return frozen_array(rows), frozen_array(upper)

    @cached_property
    def _velocity_rows(self) -> tuple[FloatArray, FloatArray]:
        """Rows of the velocity polygons for one member (7d), t = 1..H-1, and Φ's part."""
        _, gamma_p, _, phi_p = self._selectors
        normals = self.polytope.normals
        # (H-1, k, H·m) and (H-1, k, 2m)
        rows = np.einsum("km,tmv->tkv", normals, gamma_p[: self.horizon - 1])
        free = np.einsum("km,tmx->tkx", normals, phi_p[: self.horizon - 1])
        k = normals.shape[0]
        return (
            frozen_array(rows.reshape((self.horizon - 1) * k, self.nu)),
            frozen_array(free.reshape((self.horizon - 1) * k, 2 * self.model.dim)),
        )

    @cached_property
    def _terminal_rows(self) -> tuple[FloatArray, FloatArray]:
        """(7f) for one member: u(H-1) - K x(H-1) = G x_r(H-1), as rows on U_l and Φ's part."""
        m, h = self.model.dim, self.horizon
        phi, gamma = self.condensed
        k = self.terminal.k
        rows = np.zeros((m, h * m))
        rows[:, (h - 1) * m :] = np.eye(m)
        if h >= 2:
            rows -= k @ gamma[(h - 2) * 2 * m : (h - 1) * 2 * m]
            free = k @ phi[(h - 2) * 2 * m : (h - 1) * 2 * m]
        else:
            free = k.copy()
        return frozen_array(rows), frozen_array(free)


@dataclass(frozen=True, slots=True)
class ProblemData:
    """The numbers of one instance of a problem (change every step or iteration).

    Attributes:
        x0: (d, 2m) measured states of the members at k.
        reference: (H+1, 2m) reference states x_r(k..k+H).
        z: (d, H, 2m) consensus plans Z over t = 1..H (ignored when ρ = 0).
        lam: (d, H, 2m) multipliers λ (ignored when ρ = 0).
        plan_position_m: (d, H, m) positions the non-convex constraints are linearised about.
        obstacle_position_m: (n_o, H, m) predicted obstacle positions (17) at t = 1..H.
        obstacle_radius_m: (n_o,) required distances r_o.
    """

    x0: FloatArray
    reference: FloatArray
    z: FloatArray
    lam: FloatArray
    plan_position_m: FloatArray
    obstacle_position_m: FloatArray
    obstacle_radius_m: FloatArray


def linear_term(structure: ProblemStructure, data: ProblemData) -> FloatArray:
    """g of the augmented cost (10): tracking, multiplier and penalty parts.

    Only this vector changes between ADMM iterations of one step; the part that does
    not depend on Z and λ is :func:`linear_term_base`.
    """
    return consensus_linear_term(structure, linear_term_base(structure, data), data.z, data.lam)


def linear_term_base(structure: ProblemStructure, data: ProblemData) -> FloatArray:
    """(d, H·m) part of g fixed within a step: Γᵀ(2w Q̄ (Φx0 - X_r) + ρ Φx0)."""
    phi, gamma = structure.condensed
    qbar, _ = structure.stage_weight_blocks
    free = data.x0 @ phi.T  # (d, H·2m)
    weights = np.asarray(structure.weights)[:, None]
    rhs = 2.0 * weights * ((free - data.reference[1:].reshape(1, -1)) @ qbar)
    if structure.rho > 0.0:
        rhs += structure.rho * free
    return rhs @ gamma


def consensus_linear_term(
    structure: ProblemStructure, base: FloatArray, z: FloatArray, lam: FloatArray
) -> FloatArray:
    """g = base + Γᵀ(λ - ρZ) of (10), flattened to (d·H·m,)."""
    if structure.rho <= 0.0:
        return base.reshape(-1).copy()
    _, gamma = structure.condensed
    d = structure.members
    return (base + (lam.reshape(d, -1) - structure.rho * z.reshape(d, -1)) @ gamma).reshape(-1)


def equality_rows(structure: ProblemStructure, data: ProblemData) -> tuple[FloatArray, FloatArray]:
    """(A_eq, b_eq) of the terminal inputs (7f) for every member."""
    m, h = structure.model.dim, structure.horizon
    rows, free = structure._terminal_rows
    a_eq = np.zeros((structure.members * m, structure.nv))
    b_eq = np.empty(structure.members * m)
    g = structure.terminal.g
    xr_prev = data.reference[h - 1]
    for a in range(structure.members):
        a_eq[a * m : (a + 1) * m, a * structure.nu : (a + 1) * structure.nu] = rows
        b_eq[a * m : (a + 1) * m] = free @ data.x0[a] + g @ xr_prev
    return a_eq, b_eq


def inequality_rows(
    structure: ProblemStructure, data: ProblemData
) -> tuple[FloatArray, FloatArray, np.ndarray, np.ndarray]:
    """(C, c_upper, row_kind, soft) for (7d), (7e)/(13), (6)/(14) and (16).

    The separation and obstacle rows are the half-spaces ηᵀ(q_a - q_b) >= r with η
    the unit direction between the linearisation plans: an inner approximation.
    """
    h, nu = structure.horizon, structure.nu
    gamma_q, _, phi_q, _ = structure._selectors
    vel_rows, vel_free = structure._velocity_rows
    in_rows, in_upper = structure._input_rows
    offset = structure.polytope.offset
    d = structure.members
    blocks: list[np.ndarray] = []
    uppers: list[np.ndarray] = []
    kinds: list[np.ndarray] = []
    softs: list[np.ndarray] = []

    for a in range(d):
        block = np.zeros((vel_rows.shape[0] + in_rows.shape[0], structure.nv))
        block[: vel_rows.shape[0], a * nu : (a + 1) * nu] = vel_rows
        block[vel_rows.shape[0] :, a * nu : (a + 1) * nu] = in_rows
        blocks.append(block)
        uppers.append(
            np.concatenate([offset * structure.max_speed_mps - vel_free @ data.x0[a], in_upper])
        )
        kinds.append(
            np.concatenate(
                [
                    np.full(vel_rows.shape[0], RowKind.VELOCITY, dtype=np.int8),
                    np.full(in_rows.shape[0], RowKind.INPUT, dtype=np.int8),
                ]
            )
        )
        softs.append(np.zeros(block.shape[0], dtype=bool))

    # Free (input-independent) positions of every member over t = 1..H: (d, H, m).
    free_q = np.einsum("tmx,ax->atm", phi_q, data.x0)
    plan = data.plan_position_m
    r_sep = np.asarray(structure.r_sep_m)

    relaxed_steps = np.arange(1, h + 1) >= structure.relax_from_step

    def emit(
        block: np.ndarray, const: np.ndarray, r: np.ndarray, achieved: np.ndarray, kind: RowKind
    ) -> None:
        """Rows ``block U + const >= r``, stored as ``-block U <= const - r``.

        At relaxed steps the hard bound is min(r, what the linearisation plan achieves),
        so that plan stays feasible there, and a soft row asks for the full r.
        """
        # Where the plan falls short of r (by more than solver tolerance), ask for 1 mm
        # less than it achieves: strictly feasible, no degenerate vertex. Where it meets
        # r, keep r: a relaxation there would let separations creep down.
        short_of = (achieved < r - _PLAN_TOLERANCE_M) & relaxed_steps
        r_hard = np.where(short_of, achieved - 1e-3, r)
        blocks.append(-block)
        uppers.append(const - r_hard)
        kinds.append(np.full(block.shape[0], kind, dtype=np.int8))
        softs.append(np.zeros(block.shape[0], dtype=bool))
        short = r_hard < r - 1e-12
        if short.any():
            blocks.append(-block[short])
            uppers.append((const - r)[short])
            kinds.append(np.full(int(short.sum()), kind, dtype=np.int8))
            softs.append(np.ones(int(short.sum()), dtype=bool))

    for a, b in structure.pairs:
        eta = _unit_rows(plan[a] - plan[b], fallback=free_q[a] - free_q[b])  # (H, m)
        coeff = np.einsum("tm,tmv->tv", eta, gamma_q)  # ηᵀ S_q Γ_t, (H, H·m)
        achieved = np.einsum("tm,tm->t", eta, plan[a] - plan[b])
        if structure.split_separation or structure.own_half:
            # Halves of the split at the plans' midpoint c: ηᵀ(q_a - c) >= r/2 for a (the
            # controller's own vehicle) and, when split, -ηᵀ(q_b - c) >= r/2 for b.
            mid = np.einsum("tm,tm->t", eta, 0.5 * (plan[a] + plan[b]))
            halves = [(a, 1.0, np.einsum("tm,tm->t", eta, free_q[a]) - mid)]
            if structure.split_separation:
                halves.append((b, -1.0, mid - np.einsum("tm,tm->t", eta, free_q[b])))
            for member, sign, const in halves:
                half = np.zeros((h, structure.nv))
                half[:, member * nu : (member + 1) * nu] = sign * coeff
                emit(half, const, 0.5 * r_sep, 0.5 * achieved, RowKind.SEPARATION)
            if structure.split_separation:
                continue
        # (6): ηᵀ(q_a - q_b) >= r
        pair = np.zeros((h, structure.nv))
        pair[:, a * nu : (a + 1) * nu] = coeff
        pair[:, b * nu : (b + 1) * nu] = -coeff
        emit(
            pair,
            np.einsum("tm,tm->t", eta, free_q[a] - free_q[b]),
            r_sep,
            achieved,
            RowKind.SEPARATION,
        )

    n_obs = data.obstacle_position_m.shape[0]
    for o in range(n_obs):
        q_o = data.obstacle_position_m[o]
        for a in range(d):
            eta = _unit_rows(plan[a] - q_o, fallback=free_q[a] - q_o)
            coeff = np.einsum("tm,tmv->tv", eta, gamma_q)
            block = np.zeros((h, structure.nv))
            block[:, a * nu : (a + 1) * nu] = coeff
            # (16): ηᵀ(q_a - q_o) >= r_o
            achieved = np.einsum("tm,tm->t", eta, plan[a] - q_o)
            radius = np.full(h, data.obstacle_radius_m[o])
            emit(
                block,
                np.einsum("tm,tm->t", eta, free_q[a] - q_o),
                radius,
                achieved,
                RowKind.OBSTACLE,
            )

    c = np.vstack(blocks) if blocks else np.zeros((0, structure.nv))
    return c, np.concatenate(uppers), np.concatenate(kinds), np.concatenate(softs)


def build_qp(structure: ProblemStructure, data: ProblemData) -> QpMatrices:
    """The whole QP of Problem 2 (or Problem 1) for one instance, from scratch."""
    a_eq, b_eq = equality_rows(structure, data)
    c, c_upper, kinds, soft = inequality_rows(structure, data)
    return QpMatrices(
        h=structure.hessian,
        g=linear_term(structure, data),
        a_eq=a_eq,
        b_eq=b_eq,
        c=c,
        c_upper=c_upper,
        row_kind=kinds,
        soft=soft,
    )


def predict_states(structure: ProblemStructure, x0: FloatArray, u: FloatArray) -> FloatArray:
    """States (d, H, 2m) over t = 1..H of every member for the stacked inputs ``u``."""
    phi, gamma = structure.condensed
    d, h, nx = structure.members, structure.horizon, structure.model.nx
    uu = u.reshape(d, structure.nu)
    return (x0 @ phi.T + uu @ gamma.T).reshape(d, h, nx)


def _unit_rows(diff: np.ndarray, *, fallback: np.ndarray) -> np.ndarray:
    """Row-wise unit vectors of ``diff``; rows of (near) zero length use ``fallback``,
    and if that is zero too, the x axis."""
    norm = np.linalg.norm(diff, axis=1, keepdims=True)
    fb = np.asarray(fallback, dtype=float)
    fb_norm = np.linalg.norm(fb, axis=1, keepdims=True)
    axis = np.zeros_like(fb)
    axis[:, 0] = 1.0
    fb_unit = np.where(fb_norm > 1e-9, fb / np.where(fb_norm > 1e-9, fb_norm, 1.0), axis)
    return np.where(norm > 1e-9, diff / np.where(norm > 1e-9, norm, 1.0), fb_unit)


def reference_trajectory(model: DoubleIntegrator, x_r: FloatArray, horizon: int) -> FloatArray:
    """(H+1, 2m) reference x_r(k..k+H) with x_r(k+1) = A x_r(k)."""
    out = np.empty((horizon + 1, model.nx))
    out[0] = x_r
    for t in range(horizon):
        out[t + 1] = model.a @ out[t]
    return out


def obstacle_predictions(
    obstacles: Sequence[tuple[FloatArray, FloatArray, float]],
    sample_time_s: float,
    horizon: int,
    dim: int,
) -> tuple[FloatArray, FloatArray]:
    """Positions (n_o, H, m) at t = 1..H under (17) with constant velocity, and radii."""
    if not obstacles:
        return np.zeros((0, horizon, dim)), np.zeros(0)
    t = sample_time_s * np.arange(1, horizon + 1)
    pos = np.stack([p + t[:, None] * v for p, v, _ in obstacles])
    radii = np.array([r for _, _, r in obstacles], dtype=float)
    return pos, radii
