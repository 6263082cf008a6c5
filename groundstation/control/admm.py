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

With the local stop (``AdmmParams.stop = "local"``) a neighbour j may stop iterating
before i does; i is told so (``neighbours_stopped``) and from then on takes j's last
messages, its plan x_ij and its z_j, as final: it sends j nothing more and j sends
nothing more.
"""

from __future__ import annotations

import math
from collections import OrderedDict, defaultdict
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from groundstation.control.committed import (
    CommittedPlan,
    SafetyFilter,
    braking_plan,
    half_slack,
)
from groundstation.control.model import DoubleIntegrator, TerminalDesign
from groundstation.control.params import AdmmParams, FlockParams, StopRule
from groundstation.control.problem import (
    ProblemData,
    ProblemStructure,
    QpMatrices,
    consensus_linear_term,
    equality_rows,
    inequality_blocks,
    linear_term_base,
    predict_states,
)
from groundstation.control.solver import Backend, QpWorkspace, flock_workspace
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
        committed: (H, 2m) j's committed plan seen from k (:mod:`~groundstation.control.committed`),
            or None without the safety filter.
        coupled: Whether the receiver is in N_j(k) (takes part in P_j); False for a vehicle
            that is only within the safety range and gets the committed plan alone.
    """

    sender: int
    receiver: int
    k: int
    state: FloatArray
    plan: FloatArray
    committed: FloatArray | None = None
    coupled: bool = True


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
        plan_mps2: (H, m) the whole planned input sequence u_i(k..k+H-1|k), each inside
            ū; ``input_mps2`` is its first row. With the safety filter it is the
            committed plan, which ends at rest. What a runtime may apply, shifted
            (33), in steps whose result comes too late.
        filtered: The safety filter changed the first input of ADMM's plan.
        kept: The vehicle flies its previous commitment: a vehicle in its safety range
            sent no fresh plan, or the filter's QP failed.
        relaxed: The filter relaxed rows the shifted commitment could not meet.
        half_slack_m: (j, s) per vehicle j in the safety range: how much farther than
            r_n/2 from the pair's midpoint the executed position lies (its share of the
            pair's margin beyond r_n).
        nominal_mps2: (H, m) ADMM's own plan of this step before the filter (the last
            solve of P_i, or the warm plan), for the cost gap to centralized MPC
            (:mod:`~groundstation.control.gap`); None where nothing was planned.
    """

    input_mps2: FloatArray
    fallback: bool
    infeasible: int
    solver_ms: float
    solves: int
    plan_mps2: FloatArray
    filtered: bool = False
    kept: bool = False
    relaxed: bool = False
    half_slack_m: tuple[tuple[int, float], ...] = ()
    nominal_mps2: FloatArray | None = None


STRUCTURES_KEPT = 6
"""Member counts of P_i whose structure and workspace a local controller keeps.

A vehicle's neighbour count moves by one or two from step to step, and the warm plan
always uses the count 1. On the paper scenario no controller evicts one (35 workspaces
over 300 steps, as with an unbounded cache); a flock that piles up would otherwise
hold one problem of every size up to n per vehicle (docs/benchmarks.md, "Memory")."""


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
        r_plan = flock.r_sep_m + admm.margin_m
        r_sep = [r_plan] * flock.horizon
        r_sep[0] = r_plan - alpha_m  # (14): relaxed at the first predicted step
        self._r_sep = tuple(r_sep)
        self._backend: Backend = backend
        self._filter = (
            SafetyFilter(flock, flock.r_sep_m + admm.margin_m, backend)
            if admm.safety_filter
            else None
        )
        # (structure, workspace) by member count, most recently used last; at most
        # STRUCTURES_KEPT of them.
        self._cache: OrderedDict[int, tuple[ProblemStructure, QpWorkspace]] = OrderedDict()
        self.reset()

    def reset(self) -> None:
        """Forget plans, multipliers and warm starts."""
        self._own_inputs: FloatArray | None = None  # u_ii of the plan applied last, (H, m)
        self._committed: CommittedPlan | None = None  # the plan this vehicle keeps to
        self._recent: dict[int, CommittedPlan] = {}  # commitments of the last H steps, by k
        self._previous_lam: dict[int, FloatArray] = {}
        self._last_layout: tuple[tuple[int, ...], int] | None = None  # members, obstacles
        for _, ws in self._cache.values():
            ws.reset()
        self._k = -1
        self._members: tuple[int, ...] = (self.vehicle,)

    # -- structure ---------------------------------------------------------------------
    def structure(self, members: int) -> ProblemStructure:
        """The (cached) structure of P_i with ``members`` vehicles (i first).

        The cache keeps the :data:`STRUCTURES_KEPT` member counts used last, with their
        workspaces: the matrices of P_i grow with the square of the member count, so a
        controller that saw every count of a flock packed together would hold them all.
        """
        return self._cached(members)[0]

    def _cached(self, members: int) -> tuple[ProblemStructure, QpWorkspace]:
        """The structure of P_i with ``members`` vehicles and its workspace (LRU)."""
        cached = self._cache.get(members)
        if cached is not None:
            self._cache.move_to_end(members)
            return cached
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
            split_separation=self._admm.separation == "split",
            own_half=self._admm.separation == "coupled+own",
            relax_from_step=1,  # the warm plan is a feasible point of P_i
        )
        cached = (st, flock_workspace(self._backend, self._flock.r_sep_m))
        self._cache[members] = cached
        while len(self._cache) > STRUCTURES_KEPT:
            self._cache.popitem(last=False)
        return cached

    @property
    def cached_member_counts(self) -> tuple[int, ...]:
        """Member counts whose structure is cached, least recently used first."""
        return tuple(self._cache)

    # -- phase 0 -------------------------------------------------------------------------
    def warm_plan(
        self, state: FloatArray, reference_traj: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """(states (H, 2m), inputs (H, m)) of the plan i announces and falls back on.

        The inputs of its last plan shifted by one step (33), each kept inside the
        input polygon and the next speed inside the speed polygon, then the terminal
        input κ (7f), rolled out from the measured state; braking within ū when there
        is no plan yet. So the warm plan satisfies (7d), (7e) and (7f) of this step's
        problem, and its separation and obstacle rows are relaxed to what it achieves
        where it falls short: P_i always has a feasible point (docs/paper-notes.md).
        """
        h, m, ts = self._flock.horizon, self._flock.dim, self._flock.sample_time_s
        off = self.structure(1).polytope.offset
        vmax = off * self._flock.max_speed_mps
        gain = self._terminal.k.tolist()
        ref = np.asarray(reference_traj, dtype=float)

        def kappa(x: list[float], t: int) -> list[float]:
            # (7f): u = K (x - x_r(t)), unbounded like the QP's terminal input
            e = [xi - ri for xi, ri in zip(x, ref[t].tolist(), strict=True)]
            return [sum(kr * ei for kr, ei in zip(row, e, strict=True)) for row in gain]

        states: list[list[float]] = []
        inputs: list[list[float]] = []
        x = np.asarray(state, dtype=float).tolist()
        prev = None if self._own_inputs is None else self._own_inputs.tolist()
        for t in range(h):
            if t == h - 1:
                u = kappa(x, h - 1)
            else:
                if prev is not None:
                    u = prev[t + 1] if t + 1 < h - 1 else kappa(x, t)
                else:
                    u = brake_input(np.asarray(x), self._flock).tolist()
                u = _govern(u, x[m:], off * self._input_bounds[t], vmax, ts)
            # (3): q' = q + T_s p + T_s²/2 u, p' = p + T_s u
            q, p = x[:m], x[m:]
            x = [qi + ts * pi + 0.5 * ts * ts * ui for qi, pi, ui in zip(q, p, u, strict=True)]
            x += [pi + ts * ui for pi, ui in zip(p, u, strict=True)]
            states.append(x)
            inputs.append(u)
        return np.array(states), np.array(inputs)

    def commitment(self, k: int, state: FloatArray) -> CommittedPlan:
        """The plan this vehicle keeps to, seen from step ``k`` (braking to rest from
        ``state`` before it has committed to any)."""
        if self._committed is None or self._committed.k > k:
            self._commit(braking_plan(k, np.asarray(state, dtype=float), self._flock))
        assert self._committed is not None
        return self._committed.at(k)

    def _commit(self, plan: CommittedPlan) -> None:
        self._committed = plan
        self._recent[plan.k] = plan
        for old in [j for j in self._recent if j < plan.k - self._flock.horizon]:
            del self._recent[old]

    def adopt(self, applied_k: int | None) -> None:
        """The runtime applied the result of step ``applied_k`` last (None: none yet).

        A result that came too late was not applied: the vehicle flew the commitment
        before it, and that is the one to keep to (and to announce) from now on.
        """
        if applied_k is None or self._committed is None or self._committed.k == applied_k:
            return
        plan = self._recent.get(applied_k)
        if plan is not None:
            self._committed = plan

    def announce(
        self,
        k: int,
        state: FloatArray,
        reference_traj: FloatArray,
        neighbours: Sequence[int],
        in_range: Sequence[int] = (),
    ) -> list[StateAnnouncement]:
        """Messages with x_i(k) and the warm plan for each neighbour (line 5).

        With the safety filter, every vehicle ``in_range`` (the safety range, a superset
        of the neighbours) gets the committed plan too; those outside N_i(k) get it
        alone (``coupled`` False).
        """
        self._k = k
        self._state = np.asarray(state, dtype=float)
        warm, self._warm_inputs = self.warm_plan(self._state, reference_traj)
        self._warm = frozen_array(warm)
        committed = None
        self._in_range: tuple[int, ...] = ()
        if self._filter is not None:
            self._own_commitment = self.commitment(k, self._state)
            committed = self._own_commitment.states
            self._in_range = tuple(sorted(set(in_range) | set(neighbours)))
        out = [
            StateAnnouncement(self.vehicle, j, k, self._state, self._warm, committed)
            for j in neighbours
        ]
        coupled = set(neighbours)
        out += [
            StateAnnouncement(self.vehicle, j, k, self._state, self._warm, committed, False)
            for j in self._in_range
            if j not in coupled
        ]
        return out

    # -- phase 1 -------------------------------------------------------------------------
    def begin_step(
        self,
        reference_traj: FloatArray,
        announcements: Sequence[StateAnnouncement],
        obstacle_position_m: FloatArray,
        obstacle_radius_m: FloatArray,
    ) -> None:
        """Set up P_i for this step from the neighbours' announcements.

        Announcements of vehicles only in the safety range (``coupled`` False) and the
        committed plans of all are kept for the safety filter.
        """
        current = [a for a in announcements if a.k == self._k]
        self._commitments = {a.sender: a.committed for a in current if a.committed is not None}
        self._filter_obstacles = (obstacle_position_m, obstacle_radius_m)
        anns = sorted((a for a in current if a.coupled), key=lambda a: a.sender)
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
        c, c_upper, kinds, soft = inequality_blocks(st, self._data)
        self._fixed = (a_eq, b_eq, c, c_upper, kinds, soft)
        self._g_base = linear_term_base(st, self._data)
        # Inputs of the announced plans (p(t+1) = p(t) + T_s u(t)): the working-set hint.
        vel = np.concatenate([x0[:, None, m:], z[:, :, m:]], axis=1)
        self._hint = (np.diff(vel, axis=1) / self._flock.sample_time_s).reshape(-1)
        self._plans = frozen_array(z)  # X_i: last solved plans of every member (read-only)
        self._z = z.copy()
        self._lam = np.zeros_like(z)  # Algorithm 1, line 4
        if self._admm.warm_start_multipliers:
            for a, j in enumerate(self._members):
                prev = self._previous_lam.get(j)
                if prev is not None:
                    self._lam[a, :-1] = prev[1:]
                    self._lam[a, -1] = prev[-1]
        self._solved_inputs: FloatArray | None = None
        self._infeasible = 0
        self._solver_ms = 0.0
        self._solves = 0
        self._iteration = 0
        self._final: set[int] = set()  # members that stopped: their last messages are final
        self._plans_of_me: dict[int, FloatArray] = {}  # last x_ij from each neighbour j

    @property
    def iteration(self) -> int:
        """ADMM iterations (solves of P_i) run so far this step."""
        return self._iteration

    def neighbours_stopped(self, stopped: Sequence[int]) -> None:
        """Neighbours in ``stopped`` iterate no more: their last messages are final."""
        self._final.update(j for j in stopped if j in self._members[1:])

    def current_qp(self) -> QpMatrices:
        """The QP of the next solve (only g differs from the previous one)."""
        st = self.structure(len(self._members))
        a_eq, b_eq, c, c_upper, kinds, soft = self._fixed
        g = consensus_linear_term(st, self._g_base, self._z, self._lam)
        return QpMatrices(st.hessian, g, a_eq, b_eq, c, c_upper, kinds, soft)

    # -- phase 2: (22) -------------------------------------------------------------------
    def solve(self) -> list[PlanMessage]:
        """Solve P_i and return x_ji for each neighbour j."""
        self._iteration += 1
        d = len(self._members)
        st, workspace = self._cached(d)
        active = self._previous_active(workspace) if self._iteration == 1 else None
        sol = workspace.solve(self.current_qp(), hint=self._hint, active=active)
        self._solver_ms += sol.solve_ms
        self._solves += 1
        if sol.solved and sol.u is not None:
            plans = predict_states(st, self._data.x0, sol.u)
            plans.setflags(write=False)  # shared (as views) by the messages below
            self._plans = plans
            self._solved_inputs = sol.u.reshape(d, st.horizon, self._flock.dim)[0].copy()
        else:
            # Infeasible (reported and counted) although the warm plan satisfies every row
            # (numerical trouble): the vehicle falls back on the warm plan's first input.
            self._infeasible += 1
            self._solved_inputs = None
        # Read-only views of the read-only plans: the messages share them, nobody writes.
        return [
            PlanMessage(self.vehicle, j, self._k, self._iteration, self._plans[a])
            for a, j in enumerate(self._members)
            if a > 0 and j not in self._final
        ]

    def _previous_active(self, workspace: QpWorkspace) -> np.ndarray | None:
        """The hard rows active at the end of the last step, if P_i has the same members
        and obstacles now: the rows of the same index are active again at the first solve
        of this step in 99 % of cases (paper scenario, ρ = 50), so DAQP starts there
        instead of from nothing (55 iterations a first solve on average, 16 so)."""
        if self._last_layout != (self._members, self._data.obstacle_position_m.shape[0]):
            return None
        rows = workspace.active_rows()
        if rows is None:
            return None
        c, soft = self._fixed[2], self._fixed[5]
        hard = c.shape[0] - int(np.count_nonzero(soft))  # soft rows come last; their set varies
        return rows[rows < hard]

    # -- phase 3: (23) -------------------------------------------------------------------
    def average(self, plans_of_me: Sequence[PlanMessage]) -> list[ConsensusMessage]:
        """z_i = mean of x_ii and every neighbour's plan of i (23); messages for N_i.

        A neighbour that stopped contributes its last plan of i; one that sent nothing
        this iteration (it failed) contributes nothing.
        """
        fresh = {
            p.sender: p.plan
            for p in plans_of_me
            if p.k == self._k and p.iteration == self._iteration
        }
        self._plans_of_me.update(fresh)
        senders = sorted(fresh.keys() | (self._final & self._plans_of_me.keys()))
        if senders:
            mine = np.sum([self._plans_of_me[j] for j in senders], axis=0)
            z_i = frozen_array((self._plans[0] + mine) / (1 + len(senders)))
        else:
            z_i = self._plans[0]  # a read-only view
        self._z[0] = z_i
        return [
            ConsensusMessage(self.vehicle, j, self._k, self._iteration, z_i)
            for j in self._members[1:]
            if j not in self._final
        ]

    # -- phase 4: (24) and (12) ----------------------------------------------------------
    def update(self, consensus: Sequence[ConsensusMessage]) -> float:
        """Take z_j of the neighbours, update λ_i (24); return the residual of (12).

        The residual is max over members j and steps t of ||x_ji(t) - z_j(t)||₂; the z_j
        of a neighbour that stopped stays its last one.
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
        """u_i(k) from the last solve (line 11), or the fallback (33)/braking, passed
        through the safety filter when it is on."""
        ubar = self._flock.max_accel_mps2
        self._previous_lam = {j: self._lam[a].copy() for a, j in enumerate(self._members)}
        self._last_layout = (self._members, self._data.obstacle_position_m.shape[0])
        fallback = self._solved_inputs is None
        # Fallback: the warm plan, i.e. the shifted previous plan (33) or braking.
        inputs = self._warm_inputs if fallback else self._solved_inputs
        assert inputs is not None
        self._own_inputs = inputs
        plan = _saturate_rows(np.array(inputs, dtype=float), ubar)
        nominal = frozen_array(plan)
        if self._filter is None:
            return LocalResult(
                frozen_array(plan[0]),
                fallback,
                self._infeasible,
                self._solver_ms,
                self._solves,
                nominal,
                nominal_mps2=nominal,
            )
        return self._filtered(nominal, fallback)

    def _filtered(self, nominal: FloatArray, fallback: bool) -> LocalResult:
        """Commit to the plan nearest ``nominal`` that keeps every half (or keep the last)."""
        assert self._filter is not None
        own = self._own_commitment
        if not self._commitments.keys() >= set(self._in_range):
            # No fresh plan of a vehicle in range: commit to nothing new.
            return self._keep(own, fallback, nominal)
        others = sorted(self._commitments)
        m = self._flock.dim
        others_m = (
            np.stack([self._commitments[j][:, :m] for j in others])
            if others
            else np.zeros((0, self._flock.horizon, m))
        )
        result = self._filter.solve(
            self._k, self._state, nominal, own, others_m, *self._filter_obstacles
        )
        self._solver_ms += result.solve_ms
        if result.fallback:
            return self._keep(own, fallback, nominal, relaxed=result.relaxed)
        self._commit(result.plan)
        return LocalResult(
            result.plan.inputs[0],
            fallback,
            self._infeasible,
            self._solver_ms,
            self._solves,
            result.plan.inputs,
            filtered=result.changed,
            relaxed=result.relaxed,
            half_slack_m=tuple(zip(others, result.half_slack_m.tolist(), strict=True)),
            nominal_mps2=nominal,
        )

    def _keep(
        self,
        own: CommittedPlan,
        fallback: bool,
        nominal: FloatArray | None = None,
        *,
        relaxed: bool = False,
    ) -> LocalResult:
        """Fly the commitment ``own`` (seen from this step): nothing new is committed."""
        self._commit(own)
        m = self._flock.dim
        others = sorted(self._commitments)
        slack: tuple[tuple[int, float], ...] = ()
        if others:
            others_m = np.stack([self._commitments[j][:, :m] for j in others])
            values = half_slack(own.positions_m[0], own, others_m, self._flock.r_sep_m)
            slack = tuple((j, float(v)) for j, v in zip(others, values, strict=True))
        return LocalResult(
            frozen_array(own.next_input),
            fallback,
            self._infeasible,
            self._solver_ms,
            self._solves,
            own.inputs,
            filtered=True,
            kept=True,
            relaxed=relaxed,
            half_slack_m=slack,
            nominal_mps2=nominal,
        )

    def skip_step(self, k: int, state: FloatArray) -> LocalResult:
        """A step this controller does not finish (late, or departed): its vehicle flies
        its commitment, seen from ``k``; nothing is committed and no λ is kept."""
        own = self.commitment(k, state)
        self._commit(own)
        self._own_inputs = np.array(own.inputs, dtype=float)
        return LocalResult(
            frozen_array(own.next_input), True, 0, 0.0, 0, own.inputs, filtered=True, kept=True
        )


def stopping_vehicles(
    rule: StopRule,
    epsilon: float,
    iterating: Collection[int],
    residuals: Mapping[int, float],
    neighbours: Mapping[int, Collection[int]],
) -> frozenset[int]:
    """The vehicles of ``iterating`` that stop after this ADMM iteration by (12).

    Args:
        rule: ``"global"``: all stop once every residual is <= ε; ``"local"``: vehicle i
            stops once its residual and those of its neighbours N_i are <= ε.
        epsilon: ε of (12), in state units (m and m/s).
        iterating: Vehicles still iterating.
        residuals: Vehicle → its latest residual of (12) (a vehicle that stopped keeps
            its last one); a vehicle missing here (it failed) holds nobody back.
        neighbours: Vehicle → N_i(k).

    The iteration cap and deadlines are the caller's.
    """
    if rule == "global":
        done = all(r <= epsilon for r in residuals.values())
        return frozenset(iterating) if done else frozenset()
    return frozenset(
        i
        for i in iterating
        if residuals.get(i, math.inf) <= epsilon
        and all(residuals[j] <= epsilon for j in neighbours[i] if j in residuals)
    )


def _govern(u: list[float], p: list[float], umax: float, vmax: float, ts: float) -> list[float]:
    """``u`` scaled into ||u|| <= umax, then changed so that ||p + T_s u|| <= vmax if it can.

    Plain floats: this runs H times per vehicle and step on m-vectors.
    """
    u = _saturate_list(u, umax)
    nxt = [pi + ts * ui for pi, ui in zip(p, u, strict=True)]
    speed = math.hypot(*nxt)
    if speed <= vmax:
        return u
    return _saturate_list(
        [(ni * (vmax / speed) - pi) / ts for ni, pi in zip(nxt, p, strict=True)], umax
    )


def _saturate_list(u: list[float], limit: float) -> list[float]:
    """Scale ``u`` into the ball of radius ``limit`` (keeps the direction)."""
    norm = math.hypot(*u)
    return u if norm <= limit else [ui * (limit / norm) for ui in u]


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


def _saturate_rows(rows: np.ndarray, limit: float) -> np.ndarray:
    """:func:`_saturate` for each row of ``rows`` (in place), in one pass."""
    norms = np.linalg.norm(rows, axis=1)
    over = norms > limit
    rows[over] *= (limit / norms[over])[:, None]
    return rows


__all__ = [
    "ConsensusMessage",
    "InProcessTransport",
    "LocalController",
    "LocalResult",
    "PlanMessage",
    "StateAnnouncement",
    "Transport",
    "brake_input",
    "stopping_vehicles",
]
