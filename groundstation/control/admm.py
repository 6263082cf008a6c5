"""Consensus ADMM (22)-(24) between local controllers, as message passing.

Each vehicle's :class:`LocalController` owns its local problem P_i, its solver
workspaces, its multipliers λ_i and its copy Z_i of the consensus plans. Controllers
never read each other's memory: everything they learn arrives as one of the frozen
messages below, through a :class:`Transport`. One control step is

1. ``announce``: i sends its state x_i(k) and its warm-start plan (the shifted consensus
   plan of the previous step) to each neighbour (Algorithm 1, line 5);
2. ``begin_step``: i sets Z_i from the announced plans and λ_i = 0 (line 4) and
   linearises its non-convex constraints about Z_i;
3. per ADMM iteration: ``solve`` P_i (22) and send x_ji to each neighbour j (line 8);
   ``average`` the plans of i received from its neighbours into z_i (23) and send
   z_i back; ``update`` λ_i (24) and report the residual of (12);
4. ``finish_step``: apply u_i(k) from the last solution, or a fallback.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from groundstation.control.model import DoubleIntegrator, TerminalDesign
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.problem import (
    ProblemData,
    ProblemStructure,
    QpMatrices,
    RowKind,
    build_qp,
    equality_rows,
    inequality_rows,
    linear_term,
    predict_states,
)
from groundstation.control.solver import Backend, QpWorkspace
from groundstation.control.types import FloatArray, frozen_array


@dataclass(frozen=True, slots=True)
class StateAnnouncement:
    """x_j(k) and j's warm-start plan, sent by j to each neighbour at the start of a step.

    Attributes:
        sender: Vehicle j.
        receiver: The neighbour it is for.
        k: Sample index.
        state: (2m,) measured state x_j(k).
        plan: (H, 2m) j's shifted consensus plan z_j for t = 1..H.
    """

    sender: int
    receiver: int
    k: int
    state: FloatArray
    plan: FloatArray


@dataclass(frozen=True, slots=True)
class PlanMessage:
    """x_ji: the plan of vehicle ``receiver`` made by controller ``sender`` (line 8).

    Attributes:
        sender: Controller i that solved P_i.
        receiver: Vehicle j the plan is about (and the controller it is sent to).
        k: Sample index.
        iteration: ADMM iteration (1-based).
        plan: (H, 2m) predicted states of j over t = 1..H.
    """

    sender: int
    receiver: int
    k: int
    iteration: int
    plan: FloatArray


@dataclass(frozen=True, slots=True)
class ConsensusMessage:
    """z_j of (23), computed by j and sent to each neighbour.

    Attributes:
        sender: Vehicle j.
        receiver: The neighbour it is for.
        k: Sample index.
        iteration: ADMM iteration (1-based).
        plan: (H, 2m) the consensus plan z_j over t = 1..H.
    """

    sender: int
    receiver: int
    k: int
    iteration: int
    plan: FloatArray


Message = StateAnnouncement | PlanMessage | ConsensusMessage


class Transport(Protocol):
    """Carries messages between local controllers."""

    def send(self, message: Message) -> None:
        """Queue ``message`` for ``message.receiver``."""
        ...

    def receive(self, receiver: int) -> list[Message]:
        """Take every message queued for ``receiver`` so far."""
        ...


class InProcessTransport:
    """Transport for controllers stepped by one thread: per-receiver mailboxes."""

    def __init__(self) -> None:
        self._boxes: defaultdict[int, list[Message]] = defaultdict(list)
        self.sent = 0

    def send(self, message: Message) -> None:
        """Queue ``message`` for its receiver."""
        self._boxes[message.receiver].append(message)
        self.sent += 1

    def receive(self, receiver: int) -> list[Message]:
        """Take every message queued for ``receiver``."""
        return self._boxes.pop(receiver, [])


@dataclass(frozen=True, slots=True)
class LocalResult:
    """What a local controller applies at the end of a step.

    Attributes:
        input_mps2: (m,) u_i(k), inside ū.
        fallback: Whether it is a fallback input rather than the solution of P_i.
        infeasible: Solves of P_i this step that found no solution.
        solver_ms: Time spent in the QP solver this step.
        solves: Solves of P_i this step.
    """

    input_mps2: FloatArray
    fallback: bool
    infeasible: int
    solver_ms: float
    solves: int


class LocalController:
    """Controller i of Algorithm 1: owns P_i, its workspaces, λ_i and Z_i.

    Args:
        vehicle: Index i of the vehicle.
        n_vehicles: Flock size n (sets the weight n - 1 of L_i).
        flock: Model, limits and radii.
        admm: ADMM settings.
        terminal: Terminal design shared by all vehicles.
        input_bounds_mps2: (H,) input bounds per step after (13).
        alpha_m: First-step separation relaxation of (14).
        backend: QP solver backend.
    """

    def __init__(
        self,
        vehicle: int,
        n_vehicles: int,
        flock: FlockParams,
        admm: AdmmParams,
        terminal: TerminalDesign,
        input_bounds_mps2: FloatArray,
        alpha_m: float,
        backend: Backend = "daqp",
    ) -> None:
        self.vehicle = vehicle
        self._n = n_vehicles
        self._flock = flock
        self._admm = admm
        self._terminal = terminal
        self._model = DoubleIntegrator(flock.dim, flock.sample_time_s)
        self._input_bounds = tuple(float(b) for b in input_bounds_mps2)
        r_sep = [flock.r_sep_m] * flock.horizon
        r_sep[0] = flock.r_sep_m - alpha_m  # (14): relaxed at the first predicted step
        self._r_sep = tuple(r_sep)
        self._backend: Backend = backend
        self._structures: dict[int, ProblemStructure] = {}
        self._workspaces: dict[int, QpWorkspace] = {}
        self.reset()

    def reset(self) -> None:
        """Forget plans, multipliers and warm starts."""
        self._own_plan: FloatArray | None = None  # own x_ii over t = 1..H, (H, 2m)
        self._own_inputs: FloatArray | None = None  # last solved u_ii sequence, (H, m)
        self._inputs_age = 0
        self._previous_lam: dict[int, FloatArray] = {}
        for ws in self._workspaces.values():
            ws.reset()
        self._k = -1
        self._members: tuple[int, ...] = (self.vehicle,)

    # -- structure ---------------------------------------------------------------------
    def structure(self, members: int) -> ProblemStructure:
        """The (cached) structure of P_i with ``members`` vehicles (i first)."""
        st = self._structures.get(members)
        if st is None:
            st = ProblemStructure(
                model=self._model,
                terminal=self._terminal,
                horizon=self._flock.horizon,
                weights=(float(self._n - 1),) + (1.0,) * (members - 1),
                rho=self._admm.rho,
                pairs=tuple((0, b) for b in range(1, members)),
                max_speed_mps=self._flock.max_speed_mps,
                input_bounds_mps2=self._input_bounds,
                r_sep_m=self._r_sep,
                polygon_sides=self._flock.polygon_sides,
                split_separation=self._admm.split_separation,
            )
            self._structures[members] = st
            self._workspaces[members] = QpWorkspace(self._backend)
        return st

    # -- phase 0 -------------------------------------------------------------------------
    def warm_plan(self, state: FloatArray, reference_traj: FloatArray) -> FloatArray:
        """(H, 2m) plan i announces: its own last plan x_ii shifted by one step and
        extended with the terminal controller (33), (18); a braking rollout at first.

        Linearising about the vehicles' own plans keeps the split separation
        constraints feasible: the shifted plans of two neighbours satisfied the two
        halves of the same half-space, so they are r_n apart (docs/paper-notes.md).
        """
        h = self._flock.horizon
        plan = self._own_plan
        if plan is not None:
            last = plan[-1]
            u = self._terminal.k @ (last - reference_traj[h - 1])
            nxt = self._model.a @ last + self._model.b @ _saturate(u, self._flock.max_accel_mps2)
            return np.vstack([plan[1:], nxt[None]])
        return self.braking_plan(np.asarray(state, dtype=float))

    def braking_plan(self, state: FloatArray) -> FloatArray:
        """(H, 2m) states of braking within ū from ``state`` and then holding still."""
        out = np.empty((self._flock.horizon, self._model.nx))
        x = np.asarray(state, dtype=float)
        for t in range(self._flock.horizon):
            x = self._model.a @ x + self._model.b @ brake_input(x, self._flock)
            out[t] = x
        return out

    def announce(
        self, k: int, state: FloatArray, reference_traj: FloatArray, neighbours: Sequence[int]
    ) -> list[StateAnnouncement]:
        """Messages with x_i(k) and the warm plan for each neighbour (line 5)."""
        self._k = k
        self._state = np.asarray(state, dtype=float)
        self._warm = frozen_array(self.warm_plan(self._state, reference_traj))
        self._own_plan = self._warm.copy()
        return [StateAnnouncement(self.vehicle, j, k, self._state, self._warm) for j in neighbours]

    # -- phase 1 -------------------------------------------------------------------------
    def begin_step(
        self,
        reference_traj: FloatArray,
        announcements: Sequence[StateAnnouncement],
        obstacle_position_m: FloatArray,
        obstacle_radius_m: FloatArray,
    ) -> None:
        """Set up P_i for this step from the neighbours' announcements."""
        anns = sorted((a for a in announcements if a.k == self._k), key=lambda a: a.sender)
        self._members = (self.vehicle, *(a.sender for a in anns))
        d = len(self._members)
        st = self.structure(d)
        x0 = np.vstack([self._state, *(a.state for a in anns)])
        z = np.stack([self._warm, *(a.plan for a in anns)])
        m = self._flock.dim
        self._data = ProblemData(
            x0=x0,
            reference=reference_traj,
            z=z,
            lam=np.zeros_like(z),
            plan_position_m=z[:, :, :m].copy(),  # linearise (6), (16) about Z
            obstacle_position_m=obstacle_position_m,
            obstacle_radius_m=obstacle_radius_m,
        )
        a_eq, b_eq = equality_rows(st, self._data)
        c, c_upper, kinds = inequality_rows(st, self._data)
        self._fixed = (a_eq, b_eq, c, c_upper, kinds)
        self._plans = z.copy()  # X_i: last solved plans of every member
        self._z = z.copy()
        self._lam = np.zeros_like(z)  # Algorithm 1, line 4
        if self._admm.warm_start_multipliers:
            for a, j in enumerate(self._members):
                prev = self._previous_lam.get(j)
                if prev is not None:
                    self._lam[a, :-1] = prev[1:]
                    self._lam[a, -1] = prev[-1]
        self._solved_inputs: FloatArray | None = None
        self._fallback_inputs: FloatArray | None = None
        self._infeasible = 0
        self._solver_ms = 0.0
        self._solves = 0
        self._iteration = 0

    def current_qp(self) -> QpMatrices:
        """The QP of the next solve (only g differs from the previous one)."""
        st = self.structure(len(self._members))
        data = ProblemData(
            x0=self._data.x0,
            reference=self._data.reference,
            z=self._z,
            lam=self._lam,
            plan_position_m=self._data.plan_position_m,
            obstacle_position_m=self._data.obstacle_position_m,
            obstacle_radius_m=self._data.obstacle_radius_m,
        )
        a_eq, b_eq, c, c_upper, kinds = self._fixed
        return QpMatrices(st.hessian, linear_term(st, data), a_eq, b_eq, c, c_upper, kinds)

    def current_data(self) -> ProblemData:
        """The instance data of the next solve (for tests and :func:`build_qp`)."""
        return ProblemData(
            x0=self._data.x0,
            reference=self._data.reference,
            z=self._z.copy(),
            lam=self._lam.copy(),
            plan_position_m=self._data.plan_position_m,
            obstacle_position_m=self._data.obstacle_position_m,
            obstacle_radius_m=self._data.obstacle_radius_m,
        )

    # -- phase 2: (22) -------------------------------------------------------------------
    def solve(self) -> list[PlanMessage]:
        """Solve P_i and return x_ji for each neighbour j."""
        self._iteration += 1
        d = len(self._members)
        st = self.structure(d)
        sol = self._workspaces[d].solve(self.current_qp())
        self._solver_ms += sol.solve_ms
        self._solves += 1
        if sol.solved and sol.u is not None:
            self._fallback_inputs = None
            self._plans = predict_states(st, self._data.x0, sol.u)
            self._solved_inputs = sol.u.reshape(d, st.horizon, self._flock.dim)[0].copy()
        else:
            # Infeasible (reported and counted): the fallback plan violates the
            # separation, obstacle and speed rows as little as it can within ū.
            self._infeasible += 1
            qp = self.current_qp()
            soft = np.isin(qp.row_kind, (RowKind.SEPARATION, RowKind.OBSTACLE, RowKind.VELOCITY))
            relaxed = self._workspaces[d].solve_relaxed(qp, soft)
            self._solver_ms += relaxed.solve_ms
            if relaxed.u is not None:
                self._plans = predict_states(st, self._data.x0, relaxed.u)
                self._fallback_inputs = relaxed.u.reshape(d, st.horizon, self._flock.dim)[0].copy()
            self._solved_inputs = None
        return [
            PlanMessage(self.vehicle, j, self._k, self._iteration, frozen_array(self._plans[a]))
            for a, j in enumerate(self._members)
            if a > 0
        ]

    # -- phase 3: (23) -------------------------------------------------------------------
    def average(self, plans_of_me: Sequence[PlanMessage]) -> list[ConsensusMessage]:
        """z_i = mean of x_ii and every neighbour's plan of i (23); messages for N_i."""
        mine = [p.plan for p in plans_of_me if p.k == self._k and p.iteration == self._iteration]
        z_i = (self._plans[0] + np.sum(mine, axis=0)) / (1 + len(mine)) if mine else self._plans[0]
        self._z[0] = z_i
        return [
            ConsensusMessage(self.vehicle, j, self._k, self._iteration, frozen_array(z_i))
            for j in self._members[1:]
        ]

    # -- phase 4: (24) and (12) ----------------------------------------------------------
    def update(self, consensus: Sequence[ConsensusMessage]) -> float:
        """Take z_j of the neighbours, update λ_i (24); return the residual of (12).

        The residual is max over members j and steps t of ||x_ji(t) - z_j(t)||₂.
        """
        index = {j: a for a, j in enumerate(self._members)}
        for msg in consensus:
            if msg.k == self._k and msg.iteration == self._iteration and msg.sender in index:
                self._z[index[msg.sender]] = msg.plan
        diff = self._plans - self._z
        self._lam += self._admm.rho * diff
        return float(np.max(np.linalg.norm(diff, axis=2)))

    # -- phase 5 -------------------------------------------------------------------------
    def finish_step(self) -> LocalResult:
        """u_i(k) from the last solve (line 11), or the fallback (33)/braking."""
        ubar = self._flock.max_accel_mps2
        self._previous_lam = {j: self._lam[a].copy() for a, j in enumerate(self._members)}
        fallback = self._solved_inputs is None
        if not fallback:
            assert self._solved_inputs is not None
            u = self._solved_inputs[0]
            self._own_inputs = self._solved_inputs
            self._own_plan = self._plans[0].copy()
            self._inputs_age = 0
        elif self._fallback_inputs is not None:
            # The least-violating plan of the last iteration (still within ū).
            u = self._fallback_inputs[0]
            self._own_inputs = self._fallback_inputs
            self._own_plan = self._plans[0].copy()
            self._inputs_age = 0
        else:
            u = self._fallback_input()
        u = _saturate(u, ubar)
        return LocalResult(
            frozen_array(u), fallback, self._infeasible, self._solver_ms, self._solves
        )

    def _fallback_input(self) -> FloatArray:
        """The next input of the last solved plan (33), or braking within ū when none is left."""
        self._inputs_age += 1
        own = self._own_inputs
        if own is not None and self._inputs_age < own.shape[0] - 1:
            return own[self._inputs_age]
        self._own_plan = self.braking_plan(self._state)
        return brake_input(self._state, self._flock)


def brake_input(state: FloatArray, flock: FlockParams) -> FloatArray:
    """Deceleration along -p with ||u|| <= ū that does not overshoot zero velocity."""
    m = flock.dim
    p = np.asarray(state[m:], dtype=float)
    speed = float(np.linalg.norm(p))
    if speed < 1e-12:
        return np.zeros(m)
    mag = min(flock.max_accel_mps2, speed / flock.sample_time_s)
    return -p / speed * mag


def _saturate(u: np.ndarray, limit: float) -> np.ndarray:
    """Scale ``u`` into the ball of radius ``limit`` (keeps the direction)."""
    norm = float(np.linalg.norm(u))
    return u if norm <= limit else u * (limit / norm)


__all__ = [
    "ConsensusMessage",
    "InProcessTransport",
    "LocalController",
    "LocalResult",
    "PlanMessage",
    "StateAnnouncement",
    "Transport",
    "brake_input",
    "build_qp",
]
