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
from groundstation.control.params import FlockParams
from groundstation.control.types import FloatArray, frozen_array

_PLAN_TOLERANCE_M = 1e-6  # a plan within this of a bound meets it (solver tolerance)


class RowKind(IntEnum):
    """What an inequality row of :class:`QpMatrices` encodes."""

    VELOCITY = 0  # (7d) inscribed polygon of ||p|| <= v̄
    INPUT = 1  # (7e)/(13) inscribed polygon of ||u|| <= ū(t)
    SEPARATION = 2  # (6) linearised flock-mate separation
    OBSTACLE = 3  # (16) linearised obstacle avoidance


@dataclass(frozen=True, slots=True)
class BlockRows:
    """C = [blkdiag(B, …, B); D] kept compact: one block of rows per member, then D.

    The polygon rows (7d), (7e) are the same block B on every member's inputs; only
    the coupling rows D (separation, obstacles) are stored in full. Behaves like the
    dense (ni, nv) matrix for ``@`` a vector, row indexing and ``np.asarray``.

    Attributes:
        block: (r, nu) rows B on one member's variables.
        members: Number d of members (blocks on the diagonal).
        dense: (k, d·nu) the rows after the blocks.
    """

    block: FloatArray
    members: int
    dense: FloatArray

    @property
    def shape(self) -> tuple[int, int]:
        """(ni, nv) of the dense matrix."""
        return (
            self.members * self.block.shape[0] + self.dense.shape[0],
            self.members * self.block.shape[1],
        )

    def __matmul__(self, u: np.ndarray) -> FloatArray:
        """C u for one (nv,) vector."""
        d, (r, nu) = self.members, self.block.shape
        out = np.empty(self.shape[0])
        np.matmul(np.reshape(u, (d, nu)), self.block.T, out=out[: d * r].reshape(d, r))
        np.matmul(self.dense, u, out=out[d * r :])
        return out

    def __getitem__(self, index: np.ndarray) -> FloatArray:
        """Dense rows ``index`` (integer indices or a boolean mask), (k, nv)."""
        idx = np.asarray(index)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        d, (r, nu) = self.members, self.block.shape
        out = np.zeros((idx.size, d * nu))
        in_block = idx < d * r
        at = np.flatnonzero(in_block)
        member, row = np.divmod(idx[at], r)
        out[at[:, None], member[:, None] * nu + np.arange(nu)] = self.block[row]
        out[~in_block] = self.dense[idx[~in_block] - d * r]
        return out

    def toarray(self) -> FloatArray:
        """The dense (ni, nv) matrix."""
        d, (r, nu) = self.members, self.block.shape
        out = np.zeros(self.shape)
        for a in range(d):
            out[a * r : (a + 1) * r, a * nu : (a + 1) * nu] = self.block
        out[d * r :] = self.dense
        return out

    def __array__(self, dtype: np.dtype | None = None, copy: bool | None = None) -> np.ndarray:
        """The dense matrix, for ``np.asarray`` (always a new array)."""
        return self.toarray() if dtype is None else self.toarray().astype(dtype)


@dataclass(frozen=True, slots=True)
class QpMatrices:
    """A convex QP ½UᵀHU + gᵀU, A_eq U = b_eq, C U <= c_upper.

    Attributes:
        h: (nv, nv) symmetric positive-definite Hessian.
        g: (nv,) linear term.
        a_eq: (ne, nv) equality matrix (terminal inputs (7f)).
        b_eq: (ne,) equality right-hand side.
        c: (ni, nv) inequality matrix, dense or compact (:class:`BlockRows`).
        c_upper: (ni,) inequality right-hand side.
        row_kind: (ni,) :class:`RowKind` of every inequality row.
        soft: (ni,) rows the solver may violate at a (quadratic) penalty; empty = none.
    """

    h: FloatArray
    g: FloatArray
    a_eq: FloatArray
    b_eq: FloatArray
    c: FloatArray | BlockRows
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
    def _position_weights(self) -> FloatArray:
        """(H, H) c_t(s) = (t − s − ½) T_s² for s < t, else 0: the position rows of Γ at t
        are c_t ⊗ I (checked here), q(t) = Φ_q x0 + Σ_s c_t(s) u(s)."""
        gamma_q = self._selectors[0]
        m, h = self.model.dim, self.horizon
        weights = gamma_q[:, 0, ::m]
        if not np.array_equal(np.kron(weights, np.eye(m)), gamma_q.reshape(h * m, h * m)):
            raise AssertionError("the position rows of Γ are not c_t ⊗ I")
        return frozen_array(weights)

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
    def _linear_maps(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(ΦᵀQ̄Γ, Q̄Γ, ΦᵀΓ): g's base is 2w(x0ᵀΦᵀQ̄Γ - X_rᵀQ̄Γ) + ρ x0ᵀΦᵀΓ per member."""
        phi, gamma = self.condensed
        qbar, _ = self.stage_weight_blocks
        q_gamma = qbar @ gamma
        return frozen_array(phi.T @ q_gamma), frozen_array(q_gamma), frozen_array(phi.T @ gamma)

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

    @cached_property
    def _member_polygon_rows(self) -> tuple[FloatArray, FloatArray, np.ndarray]:
        """(7d) then (7e) of one member: rows on U_l, bounds without Φx0's part, kinds."""
        vel_rows, _ = self._velocity_rows
        in_rows, in_upper = self._input_rows
        vel_upper = np.full(vel_rows.shape[0], self.polytope.offset * self.max_speed_mps)
        kinds = np.concatenate(
            [
                np.full(vel_rows.shape[0], RowKind.VELOCITY, dtype=np.int8),
                np.full(in_rows.shape[0], RowKind.INPUT, dtype=np.int8),
            ]
        )
        kinds.setflags(write=False)
        return (
            frozen_array(np.vstack([vel_rows, in_rows])),
            frozen_array(np.concatenate([vel_upper, in_upper])),
            kinds,
        )

    @cached_property
    def equality_matrix(self) -> FloatArray:
        """A_eq of (7f) for every member (block diagonal); only b_eq depends on the data."""
        m, nu = self.model.dim, self.nu
        rows, _ = self._terminal_rows
        a_eq = np.zeros((self.members * m, self.nv))
        for a in range(self.members):
            a_eq[a * m : (a + 1) * m, a * nu : (a + 1) * nu] = rows
        return frozen_array(a_eq)

    @cached_property
    def _pair_members(self) -> tuple[np.ndarray, np.ndarray]:
        """Member indices (a, b) of :attr:`pairs` as two (P,) arrays."""
        pairs = np.array(self.pairs, dtype=np.intp).reshape(-1, 2)
        return pairs[:, 0].copy(), pairs[:, 1].copy()

    @cached_property
    def _polygon_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """(row_kind, soft) of the polygon rows of every member."""
        _, _, kinds = self._member_polygon_rows
        all_kinds = np.tile(kinds, self.members)
        soft = np.zeros(all_kinds.size, dtype=bool)
        all_kinds.setflags(write=False)
        soft.setflags(write=False)
        return all_kinds, soft

    @cached_property
    def _pair_separation(self) -> FloatArray:
        """(P, H) separation r required of every pair at t = 1..H."""
        return frozen_array(np.tile(self.r_sep_m, (len(self.pairs), 1)))

    @cached_property
    def _coupling_layouts(self) -> dict[int, _CouplingLayout]:
        """Memo of the (immutable) coupling-row layouts by number of obstacles."""
        return {}

    def _coupling_layout(self, n_obstacles: int) -> _CouplingLayout:
        """Which member faces which point in each group of coupling rows (6), (16)."""
        layout = self._coupling_layouts.get(n_obstacles)
        if layout is None:
            layout = _CouplingLayout.of(self, n_obstacles)
            self._coupling_layouts[n_obstacles] = layout
        return layout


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
    tracking_x0, tracking_ref, consensus_x0 = structure._linear_maps
    weights = np.asarray(structure.weights)[:, None]
    tracking = data.x0 @ tracking_x0 - data.reference[1:].reshape(-1) @ tracking_ref
    base = (2.0 * weights) * tracking
    if structure.rho > 0.0:
        base += structure.rho * (data.x0 @ consensus_x0)
    return base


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
    """(A_eq, b_eq) of the terminal inputs (7f) for every member.

    A_eq is the structure's cached (read-only) matrix; b_eq = (Φ's part) x0 + G x_r(H-1).
    """
    _, free = structure._terminal_rows
    xr_prev = data.reference[structure.horizon - 1]
    b_eq = (data.x0 @ free.T + structure.terminal.g @ xr_prev).reshape(-1)
    return structure.equality_matrix, b_eq


def inequality_rows(
    structure: ProblemStructure, data: ProblemData
) -> tuple[FloatArray, FloatArray, np.ndarray, np.ndarray]:
    """(C, c_upper, row_kind, soft) for (7d), (7e)/(13), (6)/(14) and (16), C dense.

    The separation and obstacle rows are the half-spaces ηᵀ(q_a - q_b) >= r with η
    the unit direction between the linearisation plans: an inner approximation.

    Row order: the polygons of each member ((7d) then (7e)); the separation rows, H
    per pair (t = 1..H; in the split modes, the own halves of every pair first); H
    per obstacle and member; then all soft rows, in the same order.
    """
    c, upper, kinds, soft = inequality_blocks(structure, data)
    return c.toarray(), upper, kinds, soft


def inequality_blocks(
    structure: ProblemStructure, data: ProblemData
) -> tuple[BlockRows, FloatArray, np.ndarray, np.ndarray]:
    """:func:`inequality_rows` with C compact: the polygon block once, then the rest."""
    h, nu, nv, d = structure.horizon, structure.nu, structure.nv, structure.members
    _, _, phi_q, _ = structure._selectors
    _, vel_free = structure._velocity_rows
    poly_rows, poly_upper, _ = structure._member_polygon_rows
    x0 = data.x0
    relaxed = np.arange(1, h + 1) >= structure.relax_from_step
    free_q = np.einsum("tmx,ax->atm", phi_q, x0)  # input-free positions, (d, H, m)

    rp = poly_rows.shape[0]
    member_upper = np.empty((d, rp))
    member_upper[:] = poly_upper
    member_upper[:, : vel_free.shape[0]] -= x0 @ vel_free.T  # (7d): v̄ minus Φx0's speed
    poly_kinds_all, poly_soft = structure._polygon_layout
    grp = _coupling_groups(structure, data, free_q)
    if grp is None:
        return (
            BlockRows(poly_rows, d, np.zeros((0, nv))),
            member_upper.reshape(-1),
            poly_kinds_all.copy(),
            poly_soft.copy(),
        )
    rows, upper, kinds, soft = _group_rows(grp, d, nu, relaxed)
    return (
        BlockRows(poly_rows, d, rows),
        np.concatenate([member_upper.reshape(-1), upper]),
        np.concatenate([poly_kinds_all, kinds]),
        np.concatenate([poly_soft, soft]),
    )


@dataclass(frozen=True, slots=True)
class _CouplingLayout:
    """Index arrays of the coupling rows: groups of H rows, the pairs' then the obstacles'.

    Group g is member ``member[g]`` against point ``other[g]`` of [plans; obstacles]
    (the pair's other member b < d, or obstacle o at d + o), for obstacle o and member
    a in the order (o, a).

    Attributes:
        member: (G,) member a of each group.
        other: (G,) index of the other point.
        members: (G, 2) members of the two terms of each group's rows.
        signs: (G, 2) signs of the terms (0: no second term).
        second: groups with a second term.
        row_kind: (G·H,) kind of every row.
    """

    member: np.ndarray
    other: np.ndarray
    members: np.ndarray
    signs: np.ndarray
    second: np.ndarray
    row_kind: np.ndarray

    @staticmethod
    def of(structure: ProblemStructure, n_obstacles: int) -> _CouplingLayout:
        """The layout of ``structure`` with ``n_obstacles`` obstacles."""
        d, h = structure.members, structure.horizon
        pa, pb = structure._pair_members
        obs_member = np.arange(n_obstacles * d) % d
        member = np.concatenate([pa, obs_member])
        other = np.concatenate([pb, d + np.arange(n_obstacles * d) // d])
        signs = np.zeros((member.size, 2))
        signs[:, 0] = 1.0
        signs[: pa.size, 1] = -1.0  # (6): ηᵀ(q_a - q_b) >= r
        kind = np.full(member.size, RowKind.OBSTACLE, dtype=np.int8)
        kind[: pa.size] = RowKind.SEPARATION
        layout = _CouplingLayout(
            member=member,
            other=other,
            members=np.stack([member, np.concatenate([pb, obs_member])], axis=1),
            signs=signs,
            second=np.flatnonzero(signs[:, 1]),
            row_kind=np.repeat(kind, h),
        )
        for arr in (layout.member, layout.other, layout.members, layout.signs, layout.second):
            arr.setflags(write=False)
        layout.row_kind.setflags(write=False)
        return layout


@dataclass(frozen=True, slots=True)
class _RowGroups:
    """G groups of H rows ``Σ_terms sign·coeff U_member + const >= r`` (one per t).

    Attributes:
        members: (G, 2) member of each term.
        signs: (G, 2) sign of each term (0: absent).
        second: groups whose second term is present.
        row_kind: (G·H,) kind of every row.
        coeff: (G, H, H·m) ηᵀ S_q Γ_t.
        const: (G, H) input-free part.
        r: (G, H) required distance.
        achieved: (G, H) what the linearisation plan achieves.
    """

    members: np.ndarray
    signs: np.ndarray
    second: np.ndarray
    row_kind: np.ndarray
    coeff: np.ndarray
    const: np.ndarray
    r: np.ndarray
    achieved: np.ndarray


def _group_rows(
    grp: _RowGroups, d: int, nu: int, relaxed: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rows, upper, kind, soft) of ``grp``: G·H hard rows, then the soft rows.

    Rows ``block U + const >= r`` are stored as ``-block U <= const - r``.
    """
    n_groups, h = grp.const.shape
    r_hard, short = _relaxed_bounds(grp.r, grp.achieved, relaxed)
    flat_short = short.reshape(-1)
    n_hard = n_groups * h
    n_short = int(np.count_nonzero(flat_short))
    # The soft rows repeat the short hard ones: one array for both, no copy of the rows.
    out = np.zeros((n_hard + n_short, d * nu))
    blocks = out[:n_hard].reshape(n_groups, h, d, nu)
    blocks[np.arange(n_groups), :, grp.members[:, 0]] = -grp.signs[:, 0, None, None] * grp.coeff
    at = grp.second
    if at.size:
        blocks[at, :, grp.members[at, 1]] = -grp.signs[at, 1, None, None] * grp.coeff[at]
    upper = (grp.const - r_hard).reshape(-1)
    if not n_short:
        return out, upper, grp.row_kind, np.zeros(n_hard, dtype=bool)
    out[n_hard:] = out[:n_hard][flat_short]
    soft = np.zeros(n_hard + n_short, dtype=bool)
    soft[n_hard:] = True
    return (
        out,
        np.concatenate([upper, (grp.const - grp.r)[short]]),
        np.concatenate([grp.row_kind, grp.row_kind[flat_short]]),
        soft,
    )


def _coupling_groups(
    structure: ProblemStructure, data: ProblemData, free_q: np.ndarray
) -> _RowGroups | None:
    """(6)/(14) for every pair, then (16) for every obstacle and member, in one batch.

    Each group is a member a against another point o over t = 1..H (the pair's other
    member, or an obstacle): ηᵀ(q_a - q_o) >= r with η the unit direction between
    their plans. None if there are neither pairs nor obstacles.
    """
    plan, obstacles = data.plan_position_m, data.obstacle_position_m
    n_obs = obstacles.shape[0]
    if not structure.pairs and n_obs == 0:
        return None
    layout = structure._coupling_layout(n_obs)
    points = np.concatenate([plan, obstacles]) if n_obs else plan  # (d + n_o, H, m)
    frees = np.concatenate([free_q, obstacles]) if n_obs else free_q
    diff = plan[layout.member] - points[layout.other]  # (G, H, m)
    free_diff = free_q[layout.member] - frees[layout.other]
    eta = _unit_rows(diff, fallback=free_diff)
    # ηᵀ S_q Γ_t, (G, H, H·m): the position rows of Γ are c_t ⊗ I, so each is c_t ⊗ ηᵀ
    weights = structure._position_weights
    coeff = (weights[None, :, :, None] * eta[:, :, None, :]).reshape(eta.shape[0], eta.shape[1], -1)
    achieved = np.einsum("gtm,gtm->gt", eta, diff)
    const = np.einsum("gtm,gtm->gt", eta, free_diff)
    n_pairs = len(structure.pairs)
    r = np.empty(achieved.shape)
    r[:n_pairs] = structure._pair_separation
    r[n_pairs:] = np.repeat(data.obstacle_radius_m, structure.members)[:, None]
    grp = _RowGroups(
        layout.members, layout.signs, layout.second, layout.row_kind, coeff, const, r, achieved
    )
    if structure.split_separation or structure.own_half:
        return _split_pairs(structure, grp, eta, plan, free_q)
    return grp


def _split_pairs(
    structure: ProblemStructure,
    grp: _RowGroups,
    eta: np.ndarray,
    plan: np.ndarray,
    free_q: np.ndarray,
) -> _RowGroups:
    """``grp`` with each pair's groups replaced by the halves of its split (and the pair).

    Halves of the split at the plans' midpoint c: ηᵀ(q_a - c) >= r/2 for a (the
    controller's own vehicle) and, when split, -ηᵀ(q_b - c) >= r/2 for b; with
    ``own_half`` the coupled rows (6) as well. Row order: the own halves of every
    pair, then the other halves (or the coupled rows), then the obstacles.
    """
    h = structure.horizon
    pa, pb = structure._pair_members
    n = pa.size
    e = eta[:n]
    mid = np.einsum("ptm,ptm->pt", e, 0.5 * (plan[pa] + plan[pb]))
    own = np.einsum("ptm,ptm->pt", e, free_q[pa]) - mid
    half_r, half_achieved = 0.5 * grp.r[:n], 0.5 * grp.achieved[:n]
    pair_members = grp.members[:n]
    parts = [(pair_members, (1.0, 0.0), own, half_r, half_achieved)]
    if structure.split_separation:
        other = mid - np.einsum("ptm,ptm->pt", e, free_q[pb])
        parts.append((pair_members[:, ::-1], (-1.0, 0.0), other, half_r, half_achieved))
    else:
        parts.append((pair_members, (1.0, -1.0), grp.const[:n], grp.r[:n], grp.achieved[:n]))
    signs = np.concatenate([np.tile(p[1], (n, 1)) for p in parts] + [grp.signs[n:]])

    def joined(i: int, rest: np.ndarray) -> np.ndarray:
        return np.concatenate([p[i] for p in parts] + [rest])

    return _RowGroups(
        members=joined(0, grp.members[n:]),
        signs=signs,
        second=np.flatnonzero(signs[:, 1]),
        row_kind=np.concatenate([grp.row_kind[: n * h], grp.row_kind]),
        coeff=np.concatenate([grp.coeff[:n], grp.coeff]),
        const=joined(2, grp.const[n:]),
        r=joined(3, grp.r[n:]),
        achieved=joined(4, grp.achieved[n:]),
    )


def _relaxed_bounds(
    r: np.ndarray, achieved: np.ndarray, relaxed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(hard bound, soft row wanted) of rows asking for ``r`` (both shaped like ``r``).

    At relaxed steps the hard bound is min(r, what the linearisation plan achieves),
    so that plan stays feasible there, and a soft row asks for the full r.
    """
    # Where the plan falls short of r (by more than solver tolerance), ask for 1 mm
    # less than it achieves: strictly feasible, no degenerate vertex. Where it meets
    # r, keep r: a relaxation there would let separations creep down.
    short_of = (achieved < r - _PLAN_TOLERANCE_M) & relaxed
    r_hard = np.where(short_of, achieved - 1e-3, r)
    return r_hard, r_hard < r - 1e-12


def build_qp(
    structure: ProblemStructure, data: ProblemData, *, compact: bool = False
) -> QpMatrices:
    """The whole QP of Problem 2 (or Problem 1) for one instance, from scratch.

    Args:
        structure: The fixed part of the problem.
        data: This instance's numbers.
        compact: C as :class:`BlockRows` (for the solver) rather than a dense matrix.
    """
    a_eq, b_eq = equality_rows(structure, data)
    blocks, c_upper, kinds, soft = inequality_blocks(structure, data)
    c = blocks if compact else blocks.toarray()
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
    """Unit vectors of ``diff`` along its last axis; vectors of (near) zero length use
    ``fallback``, and if that is zero too, the x axis."""
    norm = np.sqrt(np.einsum("...m,...m->...", diff, diff))[..., None]
    if (norm > 1e-9).all():
        return diff / norm
    fb = np.asarray(fallback, dtype=float)
    fb_norm = np.linalg.norm(fb, axis=-1, keepdims=True)
    axis = np.zeros_like(fb)
    axis[..., 0] = 1.0
    fb_unit = np.where(fb_norm > 1e-9, fb / np.where(fb_norm > 1e-9, fb_norm, 1.0), axis)
    return np.where(norm > 1e-9, diff / np.where(norm > 1e-9, norm, 1.0), fb_unit)


def reference_trajectory(model: DoubleIntegrator, x_r: FloatArray, horizon: int) -> FloatArray:
    """(H+1, 2m) reference x_r(k..k+H) with x_r(k+1) = A x_r(k)."""
    out = np.empty((horizon + 1, model.nx))
    out[0] = x_r
    for t in range(horizon):
        out[t + 1] = model.a @ out[t]
    return out


def uncoordinated_obstacles(
    position_m: FloatArray,
    velocity_mps: FloatArray,
    neighbours: Sequence[Sequence[int]],
    flock: FlockParams,
) -> list[tuple[FloatArray, FloatArray]]:
    """Per vehicle, the mates it does not coordinate with but is about to meet, as obstacles.

    For vehicle i: every j ∉ N_i ∪ {i} within 2(H+1)T_s v̄ + r_n of it (the reach of
    Assumption 2: nearer than this, two vehicles at v̄ can meet within the horizon) whose
    constant-velocity course comes within r_c of i's in the next (H+1)T_s (it is about
    to become a neighbour, possibly too fast to stop: mates keeping their distance cost
    nothing), predicted at constant velocity (17), at distance r_n. Returns (positions
    (k_i, H, m), radii (k_i,)) for each row of ``position_m`` (n, m), ordered by j.
    """
    n = position_m.shape[0]
    span = (flock.horizon + 1) * flock.sample_time_s
    reach = 2.0 * span * flock.max_speed_mps + flock.r_sep_m
    rel = position_m[None, :, :] - position_m[:, None, :]  # q_j - q_i
    vel = velocity_mps[None, :, :] - velocity_mps[:, None, :]
    speed2 = np.einsum("ijk,ijk->ij", vel, vel)
    approach = -np.einsum("ijk,ijk->ij", rel, vel)
    when = np.divide(approach, speed2, out=np.zeros_like(speed2), where=speed2 > 0.0)
    when = np.clip(when, 0.0, span)
    closest = np.linalg.norm(rel + vel * when[:, :, None], axis=2)
    gap = np.linalg.norm(rel, axis=2)
    out: list[tuple[FloatArray, FloatArray]] = []
    for i in range(n):
        near = (gap[i] <= reach) & (closest[i] <= flock.r_comm_m)
        near[i] = False
        near[list(neighbours[i])] = False
        mates = [(position_m[j], velocity_mps[j], flock.r_sep_m) for j in np.flatnonzero(near)]
        out.append(
            obstacle_predictions(mates, flock.sample_time_s, flock.horizon, position_m.shape[1])
        )
    return out


def vehicle_obstacles(
    obstacle_position_m: FloatArray,
    obstacle_radius_m: FloatArray,
    position_m: FloatArray,
    velocity_mps: FloatArray,
    neighbours: Sequence[Sequence[int]],
    flock: FlockParams,
    *,
    avoid_uncoordinated: bool,
) -> list[tuple[FloatArray, FloatArray]]:
    """The obstacles of each vehicle's P_i (positions (n_o, H, m), radii): the shared
    ones (17), then, with ``avoid_uncoordinated``, its :func:`uncoordinated_obstacles`."""
    if not avoid_uncoordinated:
        return [(obstacle_position_m, obstacle_radius_m)] * position_m.shape[0]
    return [
        (np.concatenate([obstacle_position_m, pos]), np.concatenate([obstacle_radius_m, r]))
        for pos, r in uncoordinated_obstacles(position_m, velocity_mps, neighbours, flock)
    ]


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
