"""DMPC-ADMM flock controller (Algorithm 1) stepping every local controller in turn.

This is the single-threaded composition of :class:`~groundstation.control.admm.LocalController`
over an :class:`~groundstation.control.admm.InProcessTransport`; the runtime runs the same
controllers in worker threads with another transport.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.control.admm import (
    ConsensusMessage,
    InProcessTransport,
    LocalController,
    LocalResult,
    Message,
    PlanMessage,
    StateAnnouncement,
    stopping_vehicles,
)
from groundstation.control.committed import in_range, safety_range_m, separation_bound
from groundstation.control.graph import neighbour_sets
from groundstation.control.model import (
    DoubleIntegrator,
    admm_adjustments,
    stage_weights,
    terminal_design,
)
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.problem import (
    obstacle_predictions,
    reference_trajectory,
    vehicle_obstacles,
)
from groundstation.control.solver import Backend
from groundstation.control.types import (
    ControlOutput,
    ControlStats,
    FlockState,
    Obstacle,
    Reference,
)
from groundstation.errors import ModelError


@dataclass(frozen=True, slots=True)
class StepFaults:
    """What can go wrong in one distributed step, injected by tests.

    Attributes:
        max_iterations: Stop ADMM after this many iterations (overrides the cap).
        lost: (sender, receiver) announcements that never arrive.
        late: Controllers that do not finish this step: their vehicles fly their
            commitments, and they take no part in ADMM.
        departed: Controllers that are gone: like ``late``, and their commitments are
            announced on their behalf (the runtime that flies them knows them).
    """

    max_iterations: int | None = None
    lost: frozenset[tuple[int, int]] = frozenset()
    late: frozenset[int] = frozenset()
    departed: frozenset[int] = frozenset()


class DmpcController:
    """Algorithm 1 for a whole flock, one local controller per vehicle.

    Args:
        flock: Model, limits and radii.
        admm: ADMM settings (ρ, iteration cap, ε, tightening).
        n_vehicles: Flock size n.
        backend: QP solver of the local problems.
    """

    name = "dmpc"

    def __init__(
        self,
        flock: FlockParams,
        admm: AdmmParams,
        n_vehicles: int,
        *,
        backend: Backend = "daqp",
    ) -> None:
        self.flock = flock
        self.admm = admm
        self.model = DoubleIntegrator(flock.dim, flock.sample_time_s)
        q, r = stage_weights(flock)
        self.terminal = terminal_design(self.model, q, r)
        bounds, alpha = admm_adjustments(flock, admm)
        if np.any(bounds <= 0.0):
            raise ModelError(
                "Lemma 1's tightening leaves no admissible input (ū - η1 - η2 <= 0); "
                'use tightening = "none" or a smaller ε / larger T_s'
            )
        self.alpha_m = alpha
        self.controllers = [
            LocalController(i, n_vehicles, flock, admm, self.terminal, bounds, alpha, backend)
            for i in range(n_vehicles)
        ]
        self._k = 0
        self.last_residuals: list[float] = []
        # Each vehicle's result of the last step (its plans, the filter's outcome).
        self.last_results: list[LocalResult] = []

    def _inboxes(self, transport: InProcessTransport) -> list[list[Message]]:
        """Every controller's mail, taken before any of them answers (a synchronous round)."""
        return [transport.receive(i) for i in range(len(self.controllers))]

    def reset(self) -> None:
        """Forget plans and warm starts of every local controller."""
        for c in self.controllers:
            c.reset()
        self._k = 0

    def step(
        self,
        state: FlockState,
        reference: Reference,
        obstacles: Sequence[Obstacle],
        *,
        faults: StepFaults | None = None,
    ) -> ControlOutput:
        """One sample of Algorithm 1: ADMM rounds until (12) holds or the cap is hit.

        ``stats.iterations`` counts rounds (the most any vehicle ran),
        ``stats.mean_vehicle_iterations`` the solves of P_i per vehicle. ``faults``
        injects what a distributed run meets (tests of the safety filter).
        """
        start = time.perf_counter()
        n = state.n
        if n != len(self.controllers):
            raise ModelError(f"controller built for {len(self.controllers)} vehicles, got {n}")
        x = state.stacked()
        if not np.all(np.isfinite(x)):
            raise ModelError("flock state contains NaN or inf")
        flock = self.flock
        ref = reference_trajectory(self.model, reference.stacked(), flock.horizon)
        obs_pos, obs_r = obstacle_predictions(
            [(o.position_m, o.velocity_mps, o.radius_m) for o in obstacles],
            flock.sample_time_s,
            flock.horizon,
            flock.dim,
        )
        neighbours = neighbour_sets(state.position_m, flock.r_comm_m)
        faults = faults or StepFaults()
        gone = faults.departed | faults.late
        if gone:
            # Controllers that take no part: nobody waits for their ADMM messages.
            neighbours = [
                () if i in gone else tuple(j for j in nb if j not in gone)
                for i, nb in enumerate(neighbours)
            ]
        ranges = (
            in_range(state.position_m, safety_range_m(flock))
            if self.admm.safety_filter
            else [[] for _ in range(n)]
        )
        transport = InProcessTransport()
        k = self._k
        for i, ctrl in enumerate(self.controllers):
            if i in faults.departed:
                # Its commitment is announced on its behalf (the runtime flies it).
                for msg in ctrl.announce(k, x[i], ref, [], ranges[i]):
                    transport.send(msg)
                continue
            for msg in ctrl.announce(k, x[i], ref, neighbours[i], ranges[i]):
                if (msg.sender, msg.receiver) not in faults.lost:
                    transport.send(msg)
        obstacles_of = vehicle_obstacles(
            obs_pos,
            obs_r,
            state.position_m,
            state.velocity_mps,
            neighbours,
            flock,
            avoid_uncoordinated=self.admm.avoid_uncoordinated,
        )
        for ctrl, inbox, obs in zip(
            self.controllers, self._inboxes(transport), obstacles_of, strict=True
        ):
            anns = [m for m in inbox if isinstance(m, StateAnnouncement)]
            ctrl.begin_step(ref, anns, *obs)

        # (12) after each iteration, for the whole flock or per neighbourhood
        # (AdmmParams.stop); a vehicle that stops solves no more and its neighbours take
        # its last messages as final.
        iterating = [i for i in range(n) if i not in gone]
        neighbourhoods = dict(enumerate(neighbours))
        last: dict[int, float] = {}
        iterations = 0
        cap = self.admm.max_iterations if faults.max_iterations is None else faults.max_iterations
        for iterations in range(1, cap + 1):  # noqa: B007
            if not iterating:
                break
            for i in iterating:
                for plan in self.controllers[i].solve():
                    transport.send(plan)
            inboxes = self._inboxes(transport)
            for i in iterating:
                plans = [m for m in inboxes[i] if isinstance(m, PlanMessage)]
                for z in self.controllers[i].average(plans):
                    transport.send(z)
            inboxes = self._inboxes(transport)
            for i in iterating:
                zs = [m for m in inboxes[i] if isinstance(m, ConsensusMessage)]
                last[i] = self.controllers[i].update(zs)
            stopped = stopping_vehicles(
                self.admm.stop, self.admm.epsilon, iterating, last, neighbourhoods
            )
            iterating = [i for i in iterating if i not in stopped]
            if not iterating:
                break
            if stopped:
                for i in iterating:
                    self.controllers[i].neighbours_stopped(sorted(stopped))
        residual = max(last.values(), default=0.0)
        self.last_residuals = [last.get(i, 0.0) for i in range(n)]
        vehicle_iterations = [ctrl.iteration for ctrl in self.controllers]

        results = [
            ctrl.skip_step(k, x[i]) if i in gone else ctrl.finish_step()
            for i, ctrl in enumerate(self.controllers)
        ]
        self.last_results = results
        self._k += 1
        u = np.vstack([r.input_mps2 for r in results])
        mask = np.array([r.fallback for r in results])
        stats = ControlStats(
            iterations=iterations,
            mean_vehicle_iterations=float(np.mean(vehicle_iterations)),
            residual=float(residual),
            converged=bool(residual <= self.admm.epsilon),
            compute_ms=1e3 * (time.perf_counter() - start),
            solver_ms=float(sum(r.solver_ms for r in results)),
            fallbacks=int(mask.sum()),
            infeasible=int(sum(r.infeasible for r in results)),
            filtered=sum(r.filtered for r in results),
            kept=sum(r.kept for r in results),
            relaxed=sum(r.relaxed for r in results),
            separation_bound_m=separation_bound(
                [r.half_slack_m for r in results], flock.r_sep_m + self.admm.margin_m
            ),
        )
        return ControlOutput(u, stats, mask)
