"""Centralized MPC (Problem 1): one QP over every vehicle and every pair."""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence

import numpy as np

from groundstation.control.admm import brake_input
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
    build_qp,
    obstacle_predictions,
    predict_states,
    reference_trajectory,
)
from groundstation.control.solver import Backend, flock_workspace
from groundstation.control.types import (
    ControlOutput,
    ControlStats,
    FlockState,
    Obstacle,
    Reference,
)
from groundstation.errors import ModelError


class CentralizedController:
    """Problem 1 solved as one QP each step, warm-started from the shifted plan.

    The separation constraint (7c) couples every pair of vehicles (constraint
    generation keeps only the pairs that matter in the solver's working set); it
    is linearised about the previous plan like the local problems. Unit weights,
    no consensus term.

    Args:
        flock: Model, limits and radii.
        n_vehicles: Flock size n.
        backend: QP solver.
    """

    name = "centralized"

    def __init__(self, flock: FlockParams, n_vehicles: int, *, backend: Backend = "daqp") -> None:
        self.flock = flock
        self.model = DoubleIntegrator(flock.dim, flock.sample_time_s)
        q, r = stage_weights(flock)
        self.terminal = terminal_design(self.model, q, r)
        bounds, _ = admm_adjustments(flock, AdmmParams())
        self.structure = ProblemStructure(
            model=self.model,
            terminal=self.terminal,
            horizon=flock.horizon,
            weights=(1.0,) * n_vehicles,
            rho=0.0,
            pairs=tuple(itertools.combinations(range(n_vehicles), 2)),
            max_speed_mps=flock.max_speed_mps,
            input_bounds_mps2=tuple(float(b) for b in bounds),
            r_sep_m=(flock.r_sep_m,) * flock.horizon,
            polygon_sides=flock.polygon_sides,
            relax_from_step=flock.horizon,
        )
        self._workspace = flock_workspace(backend, flock.r_sep_m)
        self.reset()

    def reset(self) -> None:
        """Forget the previous plan and warm start."""
        self._plan: np.ndarray | None = None  # (n, H, 2m)
        self._inputs: np.ndarray | None = None  # (n, H, m)
        self._age = 0
        self._workspace.reset()

    def step(
        self, state: FlockState, reference: Reference, obstacles: Sequence[Obstacle]
    ) -> ControlOutput:
        """Solve Problem 1 at k and return every vehicle's first input."""
        start = time.perf_counter()
        st = self.structure
        n, m, h = state.n, self.flock.dim, self.flock.horizon
        if n != st.members:
            raise ModelError(f"controller built for {st.members} vehicles, got {n}")
        x0 = state.stacked()
        if not np.all(np.isfinite(x0)):
            raise ModelError("flock state contains NaN or inf")
        ref = reference_trajectory(self.model, reference.stacked(), h)
        obs_pos, obs_r = obstacle_predictions(
            [(o.position_m, o.velocity_mps, o.radius_m) for o in obstacles],
            self.flock.sample_time_s,
            h,
            m,
        )
        plan = self._warm_plan(x0, ref)
        data = ProblemData(
            x0=x0,
            reference=ref,
            z=np.zeros((n, h, 2 * m)),
            lam=np.zeros((n, h, 2 * m)),
            plan_position_m=plan[:, :, :m],
            obstacle_position_m=obs_pos,
            obstacle_radius_m=obs_r,
        )
        sol = self._workspace.solve(build_qp(st, data, compact=True))
        if sol.solved and sol.u is not None:
            inputs = sol.u.reshape(n, h, m)
            self._plan = predict_states(st, x0, sol.u)
            self._inputs = inputs
            self._age = 0
            u = inputs[:, 0]
            fallback = np.zeros(n, dtype=bool)
            infeasible = 0
        else:
            u, fallback = self._fallback(x0)
            infeasible = 1
        u = _saturate_rows(u, self.flock.max_accel_mps2)
        stats = ControlStats(
            iterations=1,
            residual=0.0,
            converged=True,
            compute_ms=1e3 * (time.perf_counter() - start),
            solver_ms=sol.solve_ms,
            fallbacks=int(fallback.sum()),
            infeasible=infeasible,
        )
        return ControlOutput(u, stats, fallback)

    def _warm_plan(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Shifted previous plan extended by κ, or a κ rollout from x0 at the start."""
        h, a, b, k = self.flock.horizon, self.model.a, self.model.b, self.terminal.k
        ubar = self.flock.max_accel_mps2
        if self._plan is not None:
            last = self._plan[:, -1]
            u = _saturate_rows((last - ref[h - 1]) @ k.T, ubar)
            nxt = last @ a.T + u @ b.T
            return np.concatenate([self._plan[:, 1:], nxt[:, None]], axis=1)
        out = np.empty((x0.shape[0], h, x0.shape[1]))
        x = x0.copy()
        for t in range(h):
            u = _saturate_rows((x - ref[t]) @ k.T, ubar)
            x = x @ a.T + u @ b.T
            out[:, t] = x
        return out

    def _fallback(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Next input of the previous plan (33), or braking once it is used up."""
        n = x0.shape[0]
        self._age += 1
        if self._inputs is not None and self._age < self._inputs.shape[1] - 1:
            return self._inputs[:, self._age].copy(), np.ones(n, dtype=bool)
        u = np.vstack([brake_input(x0[i], self.flock) for i in range(n)])
        return u, np.ones(n, dtype=bool)


def _saturate_rows(u: np.ndarray, limit: float) -> np.ndarray:
    norms = np.linalg.norm(u, axis=1, keepdims=True)
    return np.where(norms > limit, u * limit / np.maximum(norms, 1e-300), u)
