"""QP solver workspaces for the local and centralized problems.

A workspace is created once per vehicle and per problem structure and solves the
successive instances of that structure warm-started, updating the solver's data
in place. Infeasibility is a result (:class:`QpSolution`), never an exception.

Constraint generation: most rows of our QPs (polygon sides of speed and input
bounds, far-away separations) are inactive. The workspace keeps a working set of
rows, solves the QP restricted to it, checks every row of the full problem and adds
the violated ones until none is. A solution of the restricted QP that satisfies
all rows is the solution of the full QP (the restricted QP is a relaxation), so
this is exact, not an approximation; and if the restricted QP is infeasible, so
is the full one.

Soft rows: a soft row in the working set gets a slack s >= 0 with the exact penalty
μ s + s²/2; a soft row outside it has s = 0 (it is satisfied, or it is added). With
the multiplier μ on s >= 0 that extends the restricted KKT point to the full problem,
so the exactness argument above holds for soft rows too.

The DAQP backend solves the least-distance form of the restricted QP: with the
Cholesky factor H = L Lᵀ (block by block, H is block diagonal over members) and
v = Lᵀ u, the cost is ½‖v‖² + (L⁻¹g)ᵀv and a row c u <= b is (c L⁻ᵀ) v <= b.
DAQP does this transformation itself for a dense H, for every row it is given, at
every setup or update of the rows; given H = I it skips it. Doing it here means once
per H (the factor) and once per row and step (rows of the working set only, cached),
so between ADMM iterations nothing but f changes.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Literal, Protocol

import numpy as np
import scipy.linalg

from groundstation.control.problem import BlockRows, QpMatrices
from groundstation.control.types import FloatArray
from groundstation.errors import ModelError

Backend = Literal["proxsuite", "daqp"]
_INF = 1e20
SOFT_PENALTY = 1e5  # μ of the exact penalty of soft rows, per m of violation
_DAQP_EQUALITY = 5  # DAQP sense flag of an equality row (active and immutable)
_DAQP_ACTIVE = 1  # DAQP sense flag of a row in the starting active set


class SolveStatus(StrEnum):
    """How a QP solve ended."""

    SOLVED = "solved"
    INFEASIBLE = "infeasible"
    MAX_ITER = "max_iter"


@dataclass(frozen=True, slots=True)
class QpSolution:
    """Result of one QP solve.

    Attributes:
        status: How it ended; only ``SOLVED`` carries a usable ``u``.
        u: (nv,) minimiser, or None.
        iterations: Solver iterations summed over constraint-generation rounds.
        rounds: Constraint-generation rounds (restricted solves).
        working_rows: Inequality rows in the final working set.
        solve_ms: Wall time of the whole call in milliseconds.
        max_violation: Largest violation of any hard row of the full QP at ``u``.
    """

    status: SolveStatus
    u: FloatArray | None
    iterations: int
    rounds: int
    working_rows: int
    solve_ms: float
    max_violation: float

    @property
    def solved(self) -> bool:
        """Whether ``u`` is the QP's solution."""
        return self.status is SolveStatus.SOLVED


class _Restricted(Protocol):
    """Solves min ½uᵀHu + gᵀu, A u = b, C u <= c for a subset of C's rows.

    ``soft`` marks the rows of ``rows`` that get a slack (see the module docstring).
    """

    def solve(
        self, qp: QpMatrices, rows: np.ndarray, soft: np.ndarray
    ) -> tuple[SolveStatus, np.ndarray | None, int]: ...


def block_size(h: np.ndarray) -> int:
    """Size b of the finest partition of ``h`` into equal diagonal blocks (nv if none).

    Off-diagonal blocks must be exactly zero; the local problems' H is block diagonal
    over members (b = H·m).
    """
    nv = int(h.shape[0])
    nonzero = h != 0.0
    for b in range(1, nv):
        if nv % b:
            continue
        nb = nv // b
        coupled = nonzero.reshape(nb, b, nb, b).any(axis=(1, 3))
        np.fill_diagonal(coupled, False)
        if not coupled.any():
            return b
    return nv


class LdpFactor:
    """H = L Lᵀ of a block-diagonal H and the change of variables v = Lᵀ u.

    Args:
        h: (nv, nv) symmetric positive-definite Hessian.

    Raises:
        ModelError: If ``h`` is not positive definite.
    """

    def __init__(self, h: np.ndarray) -> None:
        nv = int(h.shape[0])
        b = block_size(h)
        nb = nv // b
        idx = np.arange(nb)
        blocks = np.asarray(h).reshape(nb, b, nb, b)[idx, :, idx, :]  # (nb, b, b)
        linv = np.empty_like(blocks)
        eye = np.eye(b)
        for j in range(nb):
            try:
                low = scipy.linalg.cholesky(blocks[j], lower=True)
            except np.linalg.LinAlgError as e:
                raise ModelError("QP Hessian is not positive definite") from e
            linv[j] = scipy.linalg.solve_triangular(low, eye, lower=True)
        self.nv, self.block, self.blocks = nv, b, nb
        self._linv = linv  # L⁻¹ per block
        self._linv_t = np.ascontiguousarray(linv.transpose(0, 2, 1))  # L⁻ᵀ per block
        self._block_rows: tuple[np.ndarray, np.ndarray] | None = None

    def rows(self, c: np.ndarray) -> np.ndarray:
        """(k, nv) rows ``c`` in v: c L⁻ᵀ."""
        # One 2-D product per block: numpy's stacked matmul over the (blocks, k, b) view
        # runs its own loops instead of BLAS (1.25 against 0.31 ms for 120 rows of six
        # 45-wide blocks; the same numbers bit for bit).
        c = np.asarray(c)
        out = np.empty((c.shape[0], self.nv))
        b = self.block
        for j in range(self.blocks):
            np.matmul(c[:, j * b : (j + 1) * b], self._linv_t[j], out=out[:, j * b : (j + 1) * b])
        return out

    def linear(self, g: np.ndarray) -> np.ndarray:
        """(nv,) linear term in v: L⁻¹ g."""
        return np.matmul(self._linv, g.reshape(self.blocks, self.block, 1)).reshape(self.nv)

    def block_rows(self, block: np.ndarray) -> np.ndarray:
        """(blocks, r, b) ``block`` (r, b) in v on each diagonal block j: block L_j⁻ᵀ
        (kept for the last block given: a problem's polygon rows, the same every step)."""
        cached = self._block_rows
        if cached is None or cached[0] is not block:
            cached = (block, np.matmul(block[None], self._linv_t))
            self._block_rows = cached
        return cached[1]

    def block_inverse_t(self, j: int) -> np.ndarray:
        """(b, b) L_j⁻ᵀ of diagonal block j."""
        return self._linv_t[j]

    def back(self, v: np.ndarray) -> np.ndarray:
        """(nv,) u = L⁻ᵀ v."""
        return np.matmul(self._linv_t, v.reshape(self.blocks, self.block, 1)).reshape(self.nv)


def _rows_in_v(factor: LdpFactor, c: FloatArray | BlockRows, rows: np.ndarray) -> FloatArray:
    """Rows ``rows`` of C in v (c L⁻ᵀ); block rows touch only their member's factor."""
    if not isinstance(c, BlockRows) or c.block.shape[1] != factor.block:
        return factor.rows(c[rows])
    r, nu = c.block.shape
    out = np.zeros((rows.size, factor.nv))
    in_block = rows < c.members * r
    at = np.flatnonzero(in_block)
    if at.size:
        member, row = np.divmod(rows[at], r)
        # The polygon block is the same every step: its rows in v, per member, are kept.
        block_v = factor.block_rows(c.block)  # (members, r, nu)
        out.reshape(rows.size, c.members, nu)[at, member] = block_v[member, row]
    if at.size < rows.size:
        dense = ~in_block
        out[dense] = factor.rows(c.dense[rows[dense] - c.members * r])
    return out


class _ProxsuiteRestricted:
    """proxsuite dense workspace with a fixed row capacity, updated in place.

    Unused rows are zero with infinite bounds, so a change of working set is an
    in-place ``update`` of C and its bounds rather than a new workspace. Slacks of
    soft rows are extra variables (a new workspace when their number changes).
    """

    def __init__(self, eps_abs: float) -> None:
        self._eps_abs = eps_abs
        self._qp: Any = None
        self._dims: tuple[int, int, int] = (0, 0, 0)
        self._solved_once = False
        self._h: np.ndarray | None = None  # the Hessian in the workspace (kept alive)
        self._aug_h: tuple[object, int, np.ndarray] | None = None  # (H, slacks, [H 0; 0 I])

    def _create(self, nv: int, ne: int, capacity: int) -> Any:
        import proxsuite

        dense = proxsuite.proxqp.dense
        qp = dense.QP(
            nv, ne, capacity, box_constraints=False, dense_backend=dense.DenseBackend.PrimalDualLDLT
        )
        qp.settings.eps_abs = self._eps_abs
        qp.settings.eps_rel = 0.0
        qp.settings.max_iter = 1000
        qp.settings.verbose = False
        return qp

    def _hessian(self, qp: QpMatrices, ns: int) -> np.ndarray:
        if ns == 0:
            return qp.h
        if self._aug_h is None or self._aug_h[0] is not qp.h or self._aug_h[1] != ns:
            self._aug_h = (qp.h, ns, scipy.linalg.block_diag(qp.h, np.eye(ns)))
        return self._aug_h[2]

    def solve(
        self, qp: QpMatrices, rows: np.ndarray, soft: np.ndarray
    ) -> tuple[SolveStatus, np.ndarray | None, int]:
        import proxsuite

        ns = int(np.count_nonzero(soft))
        nu, ne = qp.nv, qp.a_eq.shape[0]
        nv = nu + ns
        k = int(rows.size) + ns
        capacity = self._dims[2]
        fresh = self._qp is None or self._dims[:2] != (nv, ne) or k > capacity
        if fresh:
            capacity = max(16, int(np.ceil(max(k, 1) * 1.5 / 16.0)) * 16)
        c = np.zeros((capacity, nv))
        lower = np.full(capacity, -_INF)
        upper = np.full(capacity, _INF)
        c[: rows.size, :nu] = qp.c[rows]
        upper[: rows.size] = qp.c_upper[rows]
        slack = nu + np.arange(ns)
        c[np.flatnonzero(soft), slack] = -1.0  # row - s <= upper
        c[rows.size + np.arange(ns), slack] = -1.0  # s >= 0
        upper[rows.size : k] = 0.0
        h = self._hessian(qp, ns)
        a_eq = np.hstack([qp.a_eq, np.zeros((ne, ns))]) if ns else qp.a_eq
        g = np.concatenate([qp.g, np.full(ns, SOFT_PENALTY)]) if ns else qp.g
        if fresh:
            self._qp = self._create(nv, ne, capacity)
            self._dims = (nv, ne, capacity)
            self._solved_once = False
            self._qp.init(h, g, a_eq, qp.b_eq, c, lower, upper)
        else:
            self._qp.update(
                H=None if self._h is h else h, g=g, A=a_eq, b=qp.b_eq, C=c, l=lower, u=upper
            )
        self._h = h
        solver = self._qp
        was_warm = self._solved_once
        if was_warm:
            solver.settings.initial_guess = (
                proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            )
        solver.solve()
        self._solved_once = True
        status = solver.results.info.status
        iters = int(solver.results.info.iter)
        out = proxsuite.proxqp.QPSolverOutput
        if status == out.PROXQP_SOLVED:
            return SolveStatus.SOLVED, np.array(solver.results.x)[:nu], iters
        if status in (out.PROXQP_PRIMAL_INFEASIBLE, out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE):
            # Warm-started after an in-place update, ProxQP can declare a feasible QP
            # infeasible; only a cold solve of the same data may say so.
            self._qp = None
            if was_warm:
                status2, x, iters2 = self.solve(qp, rows, soft)
                return status2, x, iters + iters2
            return SolveStatus.INFEASIBLE, None, iters
        self._qp = None
        return SolveStatus.MAX_ITER, None, iters


class _DaqpRestricted:
    """DAQP (dual active set) on the least-distance form of the restricted QP.

    The factor of H is computed once per Hessian, the rows of C in v once per row
    and instance of C (only rows that enter the working set), the equality rows once
    per instance of A_eq. Between ADMM iterations (same rows) only f changes:
    ``update(f=...)`` keeps DAQP's active set, which is the warm start. A new working
    set is a new setup (next to nothing with H = I) started, over the same C, from the
    active set of the last solution.

    The variables DAQP sees are [s; v]: the slacks of the soft working rows, then v.
    """

    def __init__(self, eps_abs: float) -> None:
        self._eps_abs = eps_abs
        self._factor: LdpFactor | None = None
        self._factor_of: object | None = None  # the H of the factor (kept alive)
        self._eq_of: object | None = None
        self._eq_v = np.zeros((0, 0))
        self._rows_of: object | None = None
        self._rows_v = np.zeros((0, 0))  # rows of C in v: row i of C is _rows_v[_slot[i]]
        self._slot = np.zeros(0, dtype=np.intp)  # -1: not transformed yet
        self._used = 0
        self._model: Any = None
        self._held: tuple[object, ...] = ()  # arrays of the current setup (kept alive)
        self._rows = np.zeros(0, dtype=np.int64)
        self._active_of: object | None = None  # the C of the active set below
        self._active_rows = np.zeros(0, dtype=np.intp)  # rows of C active at the last solution
        self._active_slacks = np.zeros(0, dtype=np.intp)  # soft rows whose s >= 0 was active

    def _transformed(self, qp: QpMatrices, rows: np.ndarray) -> LdpFactor:
        if self._factor is None or self._factor_of is not qp.h:
            self._factor = LdpFactor(qp.h)
            self._factor_of = qp.h
            self._eq_of = self._rows_of = None
        factor = self._factor
        if self._eq_of is not qp.a_eq:
            self._eq_v = factor.rows(qp.a_eq)
            self._eq_of = qp.a_eq
        if self._rows_of is not qp.c:
            self._slot = np.full(qp.c.shape[0], -1, dtype=np.intp)
            self._used = 0
            self._rows_of = qp.c
        new = rows[self._slot[rows] < 0]
        if new.size:
            end = self._used + new.size
            if self._rows_v.shape[0] < end or self._rows_v.shape[1] != qp.nv:
                grown = np.empty((max(64, 2 * end), qp.nv))
                if self._used:  # same C, so the same number of columns
                    grown[: self._used] = self._rows_v[: self._used]
                self._rows_v = grown
            self._rows_v[self._used : end] = _rows_in_v(factor, qp.c, new)
            self._slot[new] = np.arange(self._used, end)
            self._used = end
        return factor

    def solve(
        self, qp: QpMatrices, rows: np.ndarray, soft: np.ndarray
    ) -> tuple[SolveStatus, np.ndarray | None, int]:
        import daqp

        factor = self._transformed(qp, rows)
        ns = int(np.count_nonzero(soft))
        f = np.empty(ns + qp.nv)
        f[:ns] = SOFT_PENALTY
        f[ns:] = factor.linear(qp.g)
        held = (qp.h, qp.a_eq, qp.b_eq, qp.c, qp.c_upper, qp.soft)
        warm = (
            self._model is not None
            and all(x is y for x, y in zip(self._held, held, strict=True))
            and np.array_equal(rows, self._rows)
        )
        seeded = False
        if warm:
            self._model.update(f=f)
        else:
            self._model, seeded = self._setup(daqp, qp, rows, soft, f)
            self._held = held
            self._rows = rows.copy()
        x, _, flag, info = self._model.solve()
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        if flag in (1, 2):  # 2: soft optimal
            self._remember_active(qp, rows, soft, info)
            return SolveStatus.SOLVED, factor.back(np.asarray(x)[ns:]), iters
        self._model = None  # start the next instance from a fresh setup
        self._active_of = None  # ... and a cold one
        if warm or seeded:
            # From a previous active set, DAQP can end on a false infeasibility
            # certificate: only a cold setup may say so.
            status, u, iters2 = self.solve(qp, rows, soft)
            return status, u, iters + iters2
        if flag == -1:
            return SolveStatus.INFEASIBLE, None, iters
        return SolveStatus.MAX_ITER, None, iters

    def seed(self, c: np.ndarray | BlockRows, soft: np.ndarray, rows: np.ndarray) -> None:
        """Start the next setup over ``c`` from ``rows`` of it as the active set, and every
        soft row's s >= 0 (a soft row gives way only where nothing meets it: DAQP drops
        the few that do)."""
        self._active_rows = np.asarray(rows, dtype=np.intp)
        self._active_slacks = np.flatnonzero(soft) if soft.size else np.zeros(0, np.intp)
        self._active_of = c

    def _remember_active(
        self, qp: QpMatrices, rows: np.ndarray, soft: np.ndarray, info: object
    ) -> None:
        """Keep the rows (and slack bounds) active at this solution, by row of C."""
        lam = info.get("lam") if isinstance(info, dict) else None
        if lam is None:
            self._active_of = None
            return
        lam = np.asarray(lam)
        ne, k = qp.a_eq.shape[0], rows.size
        self._active_rows = rows[lam[ne : ne + k] != 0.0]
        self._active_slacks = rows[np.flatnonzero(soft)][lam[ne + k :] != 0.0]
        self._active_of = qp.c

    def _setup(
        self, daqp: Any, qp: QpMatrices, rows: np.ndarray, soft: np.ndarray, f: np.ndarray
    ) -> tuple[Any, bool]:
        """A DAQP model of the restricted QP in v, and whether it starts from a seed.

        Rows: A_eq, the working rows, then s >= 0 for each slack. The slack bounds are
        general rows, not DAQP's simple bounds: with simple bounds present, DAQP 0.11
        makes little use of a starting active set (measured: 35 iterations instead of
        1 from the exact final set). Over the same C (another round, a later ADMM
        iteration), the model starts from the rows active at the last solution; DAQP
        drops from it whatever no longer binds. (Starting a new C from the rows the hint
        meets with equality was tried: more iterations than a cold start.)
        """
        ns, nv, ne, k = int(np.count_nonzero(soft)), qp.nv, qp.a_eq.shape[0], rows.size
        n = ns + nv
        slots = self._slot[rows]
        if ns:
            a = np.zeros((ne + k + ns, n))
            a[:ne, ns:] = self._eq_v
            a[ne : ne + k, ns:] = self._rows_v[slots]
            slack = np.arange(ns)
            a[ne + np.flatnonzero(soft), slack] = -1.0  # row - s <= upper
            a[ne + k + slack, slack] = -1.0  # -s <= 0
        else:
            a = np.empty((ne + k, n))
            a[:ne] = self._eq_v
            if k:
                np.take(self._rows_v, slots, axis=0, out=a[ne:])
        upper = np.empty(ne + k + ns)
        lower = np.full(upper.size, -_INF)
        upper[:ne] = lower[:ne] = qp.b_eq
        upper[ne : ne + k] = qp.c_upper[rows]
        upper[ne + k :] = 0.0
        sense = np.zeros(upper.size, dtype=np.int32)
        sense[:ne] = _DAQP_EQUALITY
        seeded = self._active_of is qp.c
        if seeded:
            # Row masks over C rather than np.isin (a sort per call, for a few rows).
            active = np.zeros(qp.c.shape[0], dtype=bool)
            active[self._active_rows] = True
            sense[ne + np.flatnonzero(active[rows])] = _DAQP_ACTIVE
            if ns:
                soft_rows = rows[np.flatnonzero(soft)]
                active[:] = False
                active[self._active_slacks] = True
                sense[ne + k + np.flatnonzero(active[soft_rows])] = _DAQP_ACTIVE
        eye = identity(n)  # the model holds its own reference to it
        model = daqp.Model()
        model.settings = {"primal_tol": self._eps_abs}
        flag, _ = model.setup(eye, f, a, upper, lower, sense)
        if flag < 0 and seeded:  # the starting set was unusable: start cold
            sense[ne:] = 0
            model = daqp.Model()
            model.settings = {"primal_tol": self._eps_abs}
            model.setup(eye, f, a, upper, lower, sense)
            seeded = False
        return model, seeded


@functools.lru_cache(maxsize=32)
def identity(n: int) -> np.ndarray:
    """H = I of size n for DAQP's least-distance form, shared by every workspace.

    DAQP only reads it. The cache is bounded: a workspace used to keep one identity per
    size it had set up, and the sizes (variables plus the slacks of the soft working
    rows) vary from setup to setup, so 100 vehicles held hundreds of MB after 50 steps.
    """
    return np.eye(n)


KEEP_SLACK_PER_R_SEP = 0.12
"""Rows this close to their bound (as a fraction of r_n) start in the working set."""
ADD_MARGIN_PER_R_SEP = 0.06
"""When rows are added, those this close (as a fraction of r_n) come along."""


class QpWorkspace:
    """Warm-started, in-place-updated solver of successive instances of one QP structure.

    Args:
        backend: ``"daqp"`` (default, measured faster here) or ``"proxsuite"``.
        tolerance: Feasibility tolerance of rows and solver (absolute).
        max_rounds: Constraint-generation rounds before giving up (``MAX_ITER``).
        keep_slack: Rows within this of their bound at the hint or previous solution start in
            the working set of the next instance with other rows.
        add_margin: When rows are added, those with slack below this come along.

    Soft rows (``QpMatrices.soft``) get a slack with an exact penalty in both backends.
    """

    def __init__(
        self,
        backend: Backend = "daqp",
        *,
        tolerance: float = 1e-7,
        max_rounds: int = 50,
        keep_slack: float = 0.6,
        add_margin: float = 0.3,
    ) -> None:
        if backend == "proxsuite":
            self._solver: _Restricted = _ProxsuiteRestricted(tolerance)
        elif backend == "daqp":
            self._solver = _DaqpRestricted(tolerance)
        else:
            raise ModelError(f"unknown QP backend {backend!r}")
        self.backend = backend
        self._tol = tolerance
        self._max_rounds = max_rounds
        self._keep_slack = keep_slack
        self._add_margin = add_margin
        self._shape: tuple[int, int, int] | None = None
        self._previous: np.ndarray | None = None
        self._working: np.ndarray | None = None
        self._near: np.ndarray | None = None  # rows near their bound at the last solution
        self._rows_of: object | None = None
        self._checked: list[object] = [None] * 4  # H, A_eq, b_eq, c_upper checked last

    def reset(self) -> None:
        """Forget the warm start and working set."""
        self._shape = None
        self._previous = None
        self._working = None

    def _check(self, qp: QpMatrices, hint: np.ndarray | None) -> None:
        """Refuse non-finite vectors and matrices other than C (each once per instance).

        C is checked through the products ``C x`` the workspace computes anyway with a
        finite x: a NaN or inf entry makes its row's product NaN or inf (IEEE: inf·0 is
        NaN), see :meth:`_slack`; and in full when a solve fails.
        """
        for i, (name, arr) in enumerate(
            (("H", qp.h), ("A_eq", qp.a_eq), ("b_eq", qp.b_eq), ("c_upper", qp.c_upper))
        ):
            if self._checked[i] is not arr:
                if not _finite(arr):
                    raise ModelError(f"QP data {name} contains NaN or inf")
                self._checked[i] = arr  # kept alive, so its id is not reused
        if not _finite(qp.g):
            raise ModelError("QP data g contains NaN or inf")
        if hint is not None and not _finite(hint):
            raise ModelError("QP hint contains NaN or inf")

    @staticmethod
    def _slack(qp: QpMatrices, x: np.ndarray) -> np.ndarray:
        """C x - c_upper for a finite x; raises if C has a non-finite entry."""
        with np.errstate(invalid="ignore", over="ignore"):
            slack = qp.c @ x
        slack -= qp.c_upper
        if not _finite(slack):
            raise ModelError("QP data C contains NaN or inf")
        return slack

    def active_rows(self) -> np.ndarray | None:
        """Rows of the last solved QP's C active at its solution (DAQP only; None if
        unknown)."""
        solver = self._solver
        if isinstance(solver, _DaqpRestricted) and solver._active_of is not None:
            return solver._active_rows.copy()
        return None

    def solve(
        self,
        qp: QpMatrices,
        *,
        hint: np.ndarray | None = None,
        active: np.ndarray | None = None,
    ) -> QpSolution:
        """Solve ``qp`` exactly, warm-started from the previous instance of the same shape.

        Soft rows (``qp.soft``) get a slack variable s >= 0 with the exact penalty
        μ s + s²/2 (μ = :data:`SOFT_PENALTY`): a soft row is violated only where no
        solution satisfies it. The returned ``u`` is without the slacks.

        Args:
            qp: The instance.
            hint: (nv,) a guess of the solution (e.g. the shifted previous plan) used to
                pick the first working set when the rows are new; otherwise the previous
                solution is used.
            active: Rows of a new C likely active at its solution (the local problems:
                the rows of the same index active at the end of the previous step, a
                measured 99 % match). They start in the working set, and DAQP starts
                from them as its active set.

        Raises:
            ModelError: On non-finite data or a Hessian that is not positive definite.
        """
        start = time.perf_counter()
        self._check(qp, hint)
        ni = qp.c.shape[0]
        shape = (qp.nv, qp.a_eq.shape[0], ni)
        if self._shape != shape:
            self._previous = None
            self._shape = shape
        soft_rows = qp.soft if qp.soft.size and qp.soft.any() else None
        prev = self._previous
        if self._working is not None and self._rows_of is qp.c and prev is not None:
            # Same rows as the previous solve (another ADMM iteration): keep the set, so
            # only the linear term of the solver's workspace changes.
            working = self._working.copy()
        elif (guess := hint if hint is not None else prev) is not None and ni:
            working = self._slack(qp, guess) > -self._keep_slack
        else:
            working = np.zeros(ni, dtype=bool)
        if active is not None and active.size and self._rows_of is not qp.c:
            near = self._near
            if near is not None and near.size <= working.size:
                working[: near.size] |= near  # rows of the same index near their bound
            working[active] = True
            if isinstance(self._solver, _DaqpRestricted):
                self._solver.seed(qp.c, qp.soft, active)
        self._rows_of = qp.c
        iterations = 0
        u: np.ndarray | None = None
        slack = np.zeros(0)
        status = SolveStatus.MAX_ITER
        rounds = 0
        for rounds in range(1, self._max_rounds + 1):  # noqa: B007
            rows = np.flatnonzero(working)
            soft = soft_rows[rows] if soft_rows is not None else np.zeros(rows.size, dtype=bool)
            status, u, its = self._solver.solve(qp, rows, soft)
            iterations += its
            if u is None:
                break
            slack = self._slack(qp, u)
            outside = slack > self._tol
            outside &= ~working
            if not outside.any():
                # Rows of the working set are the solver's business (soft ones may be
                # violated at their penalty); nothing outside it is violated: optimal.
                status = SolveStatus.SOLVED
                break
            # Add the violated rows and those about to be, to save rounds.
            working |= outside
            working |= slack > -self._add_margin
            status = SolveStatus.MAX_ITER
        if status is not SolveStatus.SOLVED:
            if not _finite(np.asarray(qp.c)):  # a failure may come from a NaN working row
                raise ModelError("QP data C contains NaN or inf")
            u = None
            self._previous = None
            self._working = None
            violation = float("inf")
        else:
            self._previous = u
            self._working = working
            self._near = slack > -self._keep_slack
            hard = slack[~soft_rows] if soft_rows is not None else slack
            violation = float(hard.max()) if hard.size else 0.0
        return QpSolution(
            status=status,
            u=u,
            iterations=iterations,
            rounds=rounds,
            working_rows=int(np.count_nonzero(working)),
            solve_ms=1e3 * (time.perf_counter() - start),
            max_violation=violation,
        )


def flock_workspace(backend: Backend, r_sep_m: float) -> QpWorkspace:
    """A :class:`QpWorkspace` for a flock problem: working-set margins on the scale of r_n.

    The rows are in metres (separation, obstacles) and in m/s and m/s² (bounds that
    scale with the flock's size too), so the margins that pick the first working set
    scale with r_n. Measured on the sitl-10 mission's own flight states (r_n = 1.5 m,
    same inputs to 1e-11): 0.6 / 0.3 (fixed, tuned on the paper's r_n = 5 m) gave a
    21.2 ms median step, 0.18 / 0.09 gave 15.0 ms; the experiment (r_n = 0.25 m) went
    from 6.3 to 3.1 ms a step; the paper scenario is unchanged (docs/benchmarks.md).
    """
    return QpWorkspace(
        backend,
        keep_slack=KEEP_SLACK_PER_R_SEP * r_sep_m,
        add_margin=ADD_MARGIN_PER_R_SEP * r_sep_m,
    )


def _finite(arr: np.ndarray) -> bool:
    """Whether every element of ``arr`` is finite."""
    return bool(np.isfinite(arr).all())
