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
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Literal, Protocol

import numpy as np

from groundstation.control.problem import QpMatrices
from groundstation.control.types import FloatArray
from groundstation.errors import ModelError

Backend = Literal["proxsuite", "daqp"]
_INF = 1e20
SOFT_PENALTY = 1e5  # μ of the exact penalty of soft rows, per m of violation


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
        max_violation: Largest violation of any row of the full QP at ``u``.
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
    """Solves min ½uᵀHu + gᵀu, A u = b, C u <= c for a subset of C's rows."""

    def solve(
        self, qp: QpMatrices, rows: np.ndarray, warm: np.ndarray | None
    ) -> tuple[SolveStatus, np.ndarray | None, int]: ...


class _ProxsuiteRestricted:
    """proxsuite dense workspace with a fixed row capacity, updated in place.

    Unused rows are zero with infinite bounds, so a change of working set is an
    in-place ``update`` of C and its bounds rather than a new workspace.
    """

    def __init__(self, eps_abs: float) -> None:
        self._eps_abs = eps_abs
        self._qp: Any = None
        self._dims: tuple[int, int, int] = (0, 0, 0)
        self._solved_once = False
        self._h: np.ndarray | None = None  # the Hessian in the workspace (kept alive)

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

    def solve(
        self, qp: QpMatrices, rows: np.ndarray, warm: np.ndarray | None
    ) -> tuple[SolveStatus, np.ndarray | None, int]:
        import proxsuite

        nv, ne = qp.nv, qp.a_eq.shape[0]
        k = int(rows.size)
        capacity = self._dims[2]
        fresh = self._qp is None or self._dims[:2] != (nv, ne) or k > capacity
        if fresh:
            capacity = max(16, int(np.ceil(max(k, 1) * 1.5 / 16.0)) * 16)
        c = np.zeros((capacity, nv))
        lower = np.full(capacity, -_INF)
        upper = np.full(capacity, _INF)
        c[:k] = qp.c[rows]
        upper[:k] = qp.c_upper[rows]
        if fresh:
            self._qp = self._create(nv, ne, capacity)
            self._dims = (nv, ne, capacity)
            self._solved_once = False
            self._qp.init(qp.h, qp.g, qp.a_eq, qp.b_eq, c, lower, upper)
        else:
            h = None if self._h is qp.h else qp.h
            self._qp.update(H=h, g=qp.g, A=qp.a_eq, b=qp.b_eq, C=c, l=lower, u=upper)
        self._h = qp.h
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
            return SolveStatus.SOLVED, np.array(solver.results.x), iters
        if status in (out.PROXQP_PRIMAL_INFEASIBLE, out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE):
            # Warm-started after an in-place update, ProxQP can declare a feasible QP
            # infeasible; only a cold solve of the same data may say so.
            self._qp = None
            if was_warm:
                status2, x, iters2 = self.solve(qp, rows, None)
                return status2, x, iters + iters2
            return SolveStatus.INFEASIBLE, None, iters
        self._qp = None
        return SolveStatus.MAX_ITER, None, iters


class _DaqpRestricted:
    """DAQP (dual active set) in a persistent ``daqp.Model``, updated in place.

    The model holds the equality rows and a fixed capacity of inequality rows
    (unused ones are zero with infinite bounds). Between ADMM iterations only the
    linear term changes: ``update(f=...)`` keeps the factorisation and the active
    set, which is the warm start. A change of working set or of the rows is an
    in-place ``update`` of A and its bounds.
    """

    def __init__(self, eps_abs: float, rho_soft: float = 1e-6) -> None:
        self._eps_abs = eps_abs
        self._rho_soft = rho_soft
        self._model: Any = None
        self._dims: tuple[int, int, int] = (0, 0, 0)
        self._held: tuple[object, ...] = ()  # arrays of the current setup (kept alive)
        self._rows = np.zeros(0, dtype=np.int64)

    def _pack(self, qp: QpMatrices, rows: np.ndarray, capacity: int) -> tuple[np.ndarray, ...]:
        ne = qp.a_eq.shape[0]
        a = np.zeros((ne + capacity, qp.nv))
        upper = np.full(ne + capacity, _INF)
        lower = np.full(ne + capacity, -_INF)
        a[:ne] = qp.a_eq
        upper[:ne] = qp.b_eq
        lower[:ne] = qp.b_eq
        k = rows.size
        a[ne : ne + k] = qp.c[rows]
        upper[ne : ne + k] = qp.c_upper[rows]
        sense = np.zeros(ne + capacity, dtype=np.int32)
        sense[:ne] = 5
        return a, upper, lower, sense

    def solve(
        self, qp: QpMatrices, rows: np.ndarray, warm: np.ndarray | None
    ) -> tuple[SolveStatus, np.ndarray | None, int]:
        import daqp

        nv, ne = qp.nv, qp.a_eq.shape[0]
        capacity = self._dims[2]
        held = (qp.h, qp.a_eq, qp.b_eq, qp.c, qp.c_upper, qp.soft)
        same_data = len(self._held) == len(held) and all(
            x is y for x, y in zip(self._held, held, strict=True)
        )
        same_rows = same_data and np.array_equal(rows, self._rows)
        fresh = self._model is None or self._dims[:2] != (nv, ne) or rows.size > capacity
        if fresh:
            capacity = max(32, int(np.ceil(max(rows.size, 1) * 1.5 / 16.0)) * 16)
            a, upper, lower, sense = self._pack(qp, rows, capacity)
            model = daqp.Model()
            # rho_soft: soft rows cost their violation squared / rho_soft (1e6 per m²
            # here), so a soft row gives way only where the hard problem has no room.
            model.settings = {"primal_tol": self._eps_abs, "rho_soft": self._rho_soft}
            model.setup(np.array(qp.h), np.array(qp.g), a, upper, lower, sense)
            self._model = model
            self._dims = (nv, ne, capacity)
        elif same_rows:
            self._model.update(f=np.array(qp.g))
        else:
            a, upper, lower, sense = self._pack(qp, rows, capacity)
            h = None if self._held and self._held[0] is qp.h else np.array(qp.h)
            self._model.update(H=h, f=np.array(qp.g), A=a, bupper=upper, blower=lower, sense=sense)
        self._held = held
        self._rows = rows.copy()
        x, _, flag, info = self._model.solve()
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        if flag in (1, 2):  # 2: soft optimal
            return SolveStatus.SOLVED, np.array(x, dtype=float), iters
        self._model = None  # start the next instance from a fresh setup
        if not fresh:
            # An in-place update keeps the previous active set, from which DAQP can
            # end on a false infeasibility certificate: only a fresh setup may say so.
            status, x2, iters2 = self.solve(qp, rows, warm)
            return status, x2, iters + iters2
        if flag == -1:
            return SolveStatus.INFEASIBLE, None, iters
        return SolveStatus.MAX_ITER, None, iters


class QpWorkspace:
    """Warm-started, in-place-updated solver of successive instances of one QP structure.

    Args:
        backend: ``"daqp"`` (default, measured faster here) or ``"proxsuite"``.
        tolerance: Feasibility tolerance of rows and solver (absolute).
        max_rounds: Constraint-generation rounds before giving up (``MAX_ITER``).
        keep_slack: Rows within this of their bound at the hint or previous solution start in
            the working set of the next instance with other rows.
        add_margin: When rows are added, those with slack below this come along.

    Soft rows (``QpMatrices.soft``) are penalised by DAQP; proxsuite treats them as hard.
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
        self._rows_of: object | None = None
        self._checked: object | None = None
        self._checked_eq: object | None = None
        self._aug_of: object | None = None
        self._aug_h: object | None = None
        self._aug_soft = np.zeros(0, dtype=np.int64)
        self._aug_rows: tuple[np.ndarray, ...] = ()

    def reset(self) -> None:
        """Forget the warm start and working set."""
        self._shape = None
        self._previous = None
        self._working = None

    def solve(self, qp: QpMatrices, *, hint: np.ndarray | None = None) -> QpSolution:
        """Solve ``qp`` exactly, warm-started from the previous instance of the same shape.

        Soft rows (``qp.soft``) get a slack variable s >= 0 with the exact penalty
        μ s + s²/2 (μ = :data:`SOFT_PENALTY`): a soft row is violated only where no
        solution satisfies it. The returned ``u`` is without the slacks.

        Args:
            qp: The instance.
            hint: (nv,) a guess of the solution (e.g. the shifted previous plan) used to
                pick the first working set when the rows are new; otherwise the previous
                solution is used.
        """
        if qp.soft.size and qp.soft.any():
            aug, aug_hint = self._with_slacks(qp, hint)
            sol = self._solve(aug, aug_hint)
            u = None if sol.u is None else sol.u[: qp.nv]
            hard = ~qp.soft
            if u is not None and hard.any():
                violation = float(np.max(qp.c[hard] @ u - qp.c_upper[hard]))
            else:
                violation = sol.max_violation
            return QpSolution(
                sol.status, u, sol.iterations, sol.rounds, sol.working_rows, sol.solve_ms, violation
            )
        return self._solve(qp, hint)

    def _with_slacks(
        self, qp: QpMatrices, hint: np.ndarray | None
    ) -> tuple[QpMatrices, np.ndarray | None]:
        """``qp`` with one slack per soft row (cached while the rows are the same).

        The hint only matters for new rows (see :meth:`_solve`), so it is extended with
        its slacks only then, not in every ADMM iteration.
        """
        new_rows = self._aug_of is not qp.c or self._aug_h is not qp.h
        if new_rows:
            soft = np.flatnonzero(qp.soft)
            ns, nv, ni = soft.size, qp.nv, qp.c.shape[0]
            h = np.zeros((nv + ns, nv + ns))
            h[:nv, :nv] = qp.h
            h[nv:, nv:] = np.eye(ns)
            c = np.zeros((ni + ns, nv + ns))
            c[:ni, :nv] = qp.c
            c[soft, nv + np.arange(ns)] = -1.0  # row - s <= upper
            c[ni:, nv:] = -np.eye(ns)  # s >= 0
            self._aug_rows = (
                h,
                np.hstack([qp.a_eq, np.zeros((qp.a_eq.shape[0], ns))]),
                c,
                np.concatenate([qp.c_upper, np.zeros(ns)]),
                np.concatenate([qp.row_kind, np.full(ns, -1, dtype=np.int8)]),
                np.zeros(0, dtype=bool),  # kept, so the backend sees the same rows object
            )
            self._aug_of, self._aug_h, self._aug_soft = qp.c, qp.h, soft
        h, a_eq, c, c_upper, kinds, no_soft = self._aug_rows
        soft = self._aug_soft
        g = np.concatenate([qp.g, np.full(soft.size, SOFT_PENALTY)])
        aug = QpMatrices(h, g, a_eq, qp.b_eq, c, c_upper, kinds, no_soft)
        aug_hint = None
        if hint is not None and new_rows:
            slack = np.maximum(qp.c[soft] @ hint - qp.c_upper[soft], 0.0)
            aug_hint = np.concatenate([hint, slack])
        return aug, aug_hint

    def _solve(self, qp: QpMatrices, hint: np.ndarray | None) -> QpSolution:
        start = time.perf_counter()
        shape = (qp.nv, qp.a_eq.shape[0], qp.c.shape[0])
        if self._checked is not qp.c or self._checked_eq is not qp.b_eq:
            # Rows are checked once per instance of the rows (they are shared by ADMM
            # iterations); g changes every solve and is checked every time.
            for name, arr in (("H", qp.h), ("A_eq", qp.a_eq), ("b_eq", qp.b_eq), ("C", qp.c)):
                if not np.all(np.isfinite(arr)):
                    raise ModelError(f"QP data {name} contains NaN or inf")
            if not np.all(np.isfinite(qp.c_upper)):
                raise ModelError("QP data c_upper contains NaN or inf")
            self._checked, self._checked_eq = qp.c, qp.b_eq
        if not np.all(np.isfinite(qp.g)):
            raise ModelError("QP data g contains NaN or inf")
        if self._shape != shape:
            self._previous = None
            self._shape = shape
        prev = self._previous
        if self._working is not None and self._rows_of is qp.c and prev is not None:
            # Same rows as the previous solve (another ADMM iteration): keep the set, so
            # only the linear term of the solver's workspace changes.
            working = self._working.copy()
        elif (guess := hint if hint is not None else prev) is not None and qp.c.shape[0]:
            working = qp.c @ guess - qp.c_upper > -self._keep_slack
        else:
            working = np.zeros(qp.c.shape[0], dtype=bool)
        self._rows_of = qp.c
        iterations = 0
        u: np.ndarray | None = None
        status = SolveStatus.MAX_ITER
        violation = np.inf
        rounds = 0
        for rounds in range(1, self._max_rounds + 1):  # noqa: B007
            rows = np.flatnonzero(working)
            status, u, its = self._solver.solve(qp, rows, prev)
            iterations += its
            if u is None:
                break
            slack = qp.c @ u - qp.c_upper if qp.c.shape[0] else np.zeros(0)
            outside = (slack > self._tol) & ~working
            hard = slack[~qp.soft] if qp.soft.size else slack
            violation = float(hard.max()) if hard.size else 0.0
            if not outside.any():
                # Rows of the working set are the solver's business (soft ones may be
                # violated at their penalty); nothing outside it is violated: optimal.
                status = SolveStatus.SOLVED
                break
            # Add the violated rows and those about to be, to save rounds.
            working |= outside | (slack > -self._add_margin)
            prev = u
            status = SolveStatus.MAX_ITER
        if status is not SolveStatus.SOLVED:
            u = None
            self._previous = None
            self._working = None
        else:
            self._previous = u
            self._working = working
        return QpSolution(
            status=status,
            u=u,
            iterations=iterations,
            rounds=rounds,
            working_rows=int(working.sum()),
            solve_ms=1e3 * (time.perf_counter() - start),
            max_violation=violation if u is not None else float("inf"),
        )
