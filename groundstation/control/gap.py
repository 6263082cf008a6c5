"""How far DMPC's plans are from centralized MPC's for the same step: the cost gap.

At a sample k the DMPC controllers hold one plan each (the own-vehicle part of their
last solve of P_i). :class:`CentralizedGap` solves Problem 1 for the same state,
reference and obstacles, linearised about those same plans, and compares the cost (5)
of both: J(DMPC) / J(centralized) − 1. It is what a controls researcher asks of a
distributed MPC ("how much does distribution cost, now?"), and it is expensive (one
QP over every vehicle and pair), so runtimes compute it in the background at a lower
rate (:mod:`groundstation.runtime.gap`), never in the control path.

A gap below zero is possible: plans short of consensus need not be feasible for
Problem 1 together (two of them may come closer than r_n), and then they cost less.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.control.model import DoubleIntegrator, stage_weights, terminal_design
from groundstation.control.params import FlockParams
from groundstation.control.problem import (
    ProblemData,
    ProblemStructure,
    build_qp,
    obstacle_predictions,
    predict_states,
    reference_trajectory,
)
from groundstation.control.solver import Backend, flock_workspace
from groundstation.control.types import FloatArray, FlockState, Obstacle, Reference
from groundstation.errors import ModelError


@dataclass(frozen=True, slots=True)
class CostGap:
    """The cost (5) of DMPC's plans against centralized MPC's at one sample.

    Attributes:
        k: The sample.
        dmpc_cost: J of the DMPC plans (unit weights, every vehicle).
        centralized_cost: J of Problem 1's solution (nan if it found none).
        solve_ms: Time of the centralized solve.
    """

    k: int
    dmpc_cost: float
    centralized_cost: float
    solve_ms: float

    @property
    def relative(self) -> float:
        """J(DMPC) / J(centralized) − 1 (nan without a centralized solution)."""
        if not math.isfinite(self.centralized_cost) or self.centralized_cost <= 0.0:
            return math.nan
        return self.dmpc_cost / self.centralized_cost - 1.0


def flock_cost(
    structure: ProblemStructure, x0: FloatArray, reference_traj: FloatArray, inputs: FloatArray
) -> float:
    """J (5) of ``inputs`` (n, H, m) from ``x0`` (n, 2m): Σ_i Σ_t ‖x − x_r‖²_Q (P at H)
    + ‖u‖²_R over u(0..H−2) (the terminal input is κ's, unweighted as in Problem 1)."""
    n = x0.shape[0]
    states = predict_states(structure, x0, np.ravel(inputs))  # (n, H, 2m)
    err = (states - reference_traj[None, 1:]).reshape(n, -1)
    qbar, rbar = structure.stage_weight_blocks
    u = np.reshape(inputs, (n, -1))
    return float(np.einsum("ia,ab,ib->", err, qbar, err) + np.einsum("ia,ab,ib->", u, rbar, u))


class CentralizedGap:
    """Problem 1 for a flock of ``n_vehicles``, solved on demand against DMPC's plans.

    Args:
        flock: Model, limits and radii (those of the DMPC controller).
        n_vehicles: Flock size n.
        backend: QP solver.
    """

    def __init__(self, flock: FlockParams, n_vehicles: int, *, backend: Backend = "daqp") -> None:
        self.flock = flock
        self._model = DoubleIntegrator(flock.dim, flock.sample_time_s)
        q, r = stage_weights(flock)
        self.structure = ProblemStructure(
            model=self._model,
            terminal=terminal_design(self._model, q, r),
            horizon=flock.horizon,
            weights=(1.0,) * n_vehicles,
            rho=0.0,
            pairs=tuple(itertools.combinations(range(n_vehicles), 2)),
            max_speed_mps=flock.max_speed_mps,
            input_bounds_mps2=(flock.max_accel_mps2,) * flock.horizon,
            r_sep_m=(flock.r_sep_m,) * flock.horizon,
            polygon_sides=flock.polygon_sides,
            relax_from_step=flock.horizon,
        )
        self._workspace = flock_workspace(backend, flock.r_sep_m)

    def evaluate(
        self,
        k: int,
        state: FlockState,
        reference: Reference,
        obstacles: Sequence[Obstacle],
        dmpc_inputs: FloatArray,
    ) -> CostGap:
        """The gap at sample ``k`` for DMPC's planned inputs ``dmpc_inputs`` (n, H, m).

        Raises:
            ModelError: On a state or plans of the wrong size, or non-finite.
        """
        st, h, m = self.structure, self.flock.horizon, self.flock.dim
        x0 = state.stacked()
        inputs = np.asarray(dmpc_inputs, dtype=float)
        if inputs.shape != (st.members, h, m) or x0.shape[0] != st.members:
            raise ModelError(
                f"cost gap for {st.members} vehicles, got plans {inputs.shape}, states {x0.shape}"
            )
        if not (np.all(np.isfinite(inputs)) and np.all(np.isfinite(x0))):
            raise ModelError("cost gap: plans or states contain NaN or inf")
        ref = reference_trajectory(self._model, reference.stacked(), h)
        obs_pos, obs_r = obstacle_predictions(
            [(o.position_m, o.velocity_mps, o.radius_m) for o in obstacles],
            self.flock.sample_time_s,
            h,
            m,
        )
        plans = predict_states(st, x0, np.ravel(inputs))
        data = ProblemData(
            x0=x0,
            reference=ref,
            z=np.zeros_like(plans),
            lam=np.zeros_like(plans),
            plan_position_m=plans[:, :, :m],  # the same linearisation as DMPC's rows
            obstacle_position_m=obs_pos,
            obstacle_radius_m=obs_r,
        )
        self._workspace.reset()
        sol = self._workspace.solve(build_qp(st, data, compact=True), hint=np.ravel(inputs))
        dmpc = flock_cost(st, x0, ref, inputs)
        central = flock_cost(st, x0, ref, sol.u) if sol.solved and sol.u is not None else math.nan
        return CostGap(k, dmpc, central, sol.solve_ms)


__all__ = ["CentralizedGap", "CostGap", "flock_cost"]
