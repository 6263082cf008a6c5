"""What the station shows of itself: frozen snapshots and the operator interface.

The station publishes one :class:`StationSnapshot` per control cycle (a single
reference swap, so readers never lock); a dashboard reads the latest with
``snapshot()`` and acts through :class:`OperatorControls`, whose every action goes
through the same safety layer as a scripted mission.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from bridges.base import FloatArray
from groundstation.control.types import Obstacle
from groundstation.safety.monitors import InterlockEvent


@dataclass(frozen=True, slots=True)
class VehicleSnapshot:
    """One vehicle at one cycle.

    Attributes:
        vehicle_id: Its name.
        status: Station status (``"flocking"``, ``"landing"``, ...).
        action: Latched interlock action name (``"NONE"`` when flying normally).
        mode: The autopilot's mode name.
        armed: Motors armed.
        landed: On the ground.
        link_ok: Link alive.
        battery_fraction: Remaining charge in [0, 1], or None.
        pose_age_s: Age of its latest pose, or None without a pose.
        position_enu_m: (3,) latest position, or None.
        velocity_enu_mps: (3,) latest velocity, or None.
        setpoint_velocity_enu_mps: (3,) last velocity setpoint sent, or None.
    """

    vehicle_id: str
    status: str
    action: str
    mode: str
    armed: bool
    landed: bool
    link_ok: bool
    battery_fraction: float | None
    pose_age_s: float | None
    position_enu_m: FloatArray | None
    velocity_enu_mps: FloatArray | None
    setpoint_velocity_enu_mps: FloatArray | None


@dataclass(frozen=True, slots=True)
class StationSnapshot:
    """The whole station at one cycle.

    Attributes:
        t_s: Time since the station started, s.
        mission: Mission name.
        phase: The mission step running (``"connect"``, ..., ``"flock"``, ``"land"``,
            ``"done"``), or ``"paused"`` while the operator holds the flock.
        vehicles: Every vehicle, in mission order.
        reference_position_m: (2,) reference position.
        reference_velocity_mps: (2,) reference velocity.
        obstacles: Mission obstacles now (plus vehicles that became obstacles).
        edges: Proximity-network edges (vehicle index pairs) among flocking vehicles.
        fence_polygon_m: (k, 2) geofence polygon, or None.
        r_sep_m: Required separation r_n.
        r_comm_m: Proximity radius r_c.
        min_separation_m: Smallest distance between airborne vehicles now (inf if < 2).
        tracking_error_m: e(k) (15) of the flocking vehicles now (NaN if none).
        iterations: ADMM iterations of the last DMPC step.
        residual: Its final residual.
        compute_ms: Its duration.
        period_ms: The control period.
        fallbacks: Vehicles on a fallback input in the last step.
        missed_deadlines: Cycles so far that overran their period.
        events: The most recent interlock events (oldest first).
        separation_bound_m: What the safety filter guaranteed between the executed
            positions of the last DMPC step (inf: no filter, or no pair in range).
        filter_changed: Vehicles whose safety filter changed ADMM's first input then.
        filter_kept: Vehicles that flew their previous commitment then.
        cost_gap: The latest sampled cost gap of DMPC's plans to centralized MPC,
            J(DMPC)/J(centralized) − 1 (nan before the first).
        guarantees: What holds for the mission's numbers, one short line each
            (:meth:`~groundstation.control.guarantee.Guarantees.lines`).
    """

    t_s: float
    mission: str
    phase: str
    vehicles: tuple[VehicleSnapshot, ...]
    reference_position_m: FloatArray
    reference_velocity_mps: FloatArray
    obstacles: tuple[Obstacle, ...]
    edges: tuple[tuple[int, int], ...]
    fence_polygon_m: FloatArray | None
    r_sep_m: float
    r_comm_m: float
    min_separation_m: float
    tracking_error_m: float
    iterations: int
    residual: float
    compute_ms: float
    period_ms: float
    fallbacks: int
    missed_deadlines: int
    events: tuple[InterlockEvent, ...]
    separation_bound_m: float = math.inf
    filter_changed: int = 0
    filter_kept: int = 0
    cost_gap: float = math.nan
    guarantees: tuple[str, ...] = ()


class OperatorControls(Protocol):
    """What an operator can do to a running station (callable from any thread).

    Every action is applied on the station's own thread at its next cycle and goes
    through the same safety layer as a scripted mission; the calls block until then
    (at most one control period) and raise what the station raised.
    """

    def snapshot(self) -> StationSnapshot | None:
        """The latest snapshot (None before the first cycle)."""
        ...

    def proceed(self) -> None:
        """Run the next mission step (connect, arm, take off, start flocking, land)
        when the station waits for the operator between steps."""
        ...

    def pause(self) -> None:
        """Hold the flock where it is (every flocking vehicle brakes and holds)."""
        ...

    def resume(self) -> None:
        """Release a pause: the flock follows the reference again."""
        ...

    def hold(self, vehicle_id: str) -> None:
        """Hold one vehicle (it leaves the flock and becomes an obstacle)."""
        ...

    def land(self, vehicle_id: str | None = None) -> None:
        """Land one vehicle, or all of them."""
        ...

    def request_estop(self, vehicle_id: str | None = None) -> None:
        """Emergency stop (land) one vehicle or all."""
        ...

    def request_kill(self, vehicle_id: str | None = None) -> str:
        """First step of a kill; returns the token that :meth:`confirm_kill` needs."""
        ...

    def confirm_kill(self, token: str) -> None:
        """Second step: stop the motors (raises ``KillRejected`` for a bad token)."""
        ...

    def set_reference_velocity(self, velocity_mps: FloatArray) -> None:
        """Change the reference velocity (2,) (clamped to v̄)."""
        ...


__all__ = ["OperatorControls", "StationSnapshot", "VehicleSnapshot"]
