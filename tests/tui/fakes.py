"""A fake station for the dashboard: a small state machine behind ``OperatorControls``.

Vehicles connect, arm, take off, flock along the reference, hold, land and are killed
when told; :meth:`FakeStation.tick` moves them on by ``dt`` (tests call it, or a
thread in the benchmark). Every operator call is recorded in ``calls`` and, like the
real station, publishes a new snapshot by swapping one reference. ``call_delay_s``
makes each call block like a station applying it at its next cycle.
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from groundstation.control.types import FloatArray, Obstacle, frozen_array
from groundstation.runtime.snapshot import StationSnapshot, VehicleSnapshot
from groundstation.safety.errors import KillRejected, UnknownVehicle
from groundstation.safety.monitors import Action, InterlockEvent
from groundstation.tui.live import DEFAULT_SEQUENCE

TAKEOFF_ALTITUDE_M = 2.0
CLIMB_MPS = 1.0
MAX_SPEED_MPS = 1.0


@dataclass
class _Vehicle:
    vid: str
    position: FloatArray
    status: str = "idle"
    action: str = "NONE"
    mode: str = "STABILIZE"
    armed: bool = False
    link_ok: bool = False
    velocity: FloatArray = field(default_factory=lambda: np.zeros(3))
    setpoint: FloatArray | None = None

    @property
    def landed(self) -> bool:
        return bool(self.position[2] <= 1e-6)


class FakeStation:
    """Stands in for ``Station`` (satisfies ``OperatorControls``).

    Args:
        n: Vehicles ``v1`` ... ``vn`` on a 2.5 m grid.
        call_delay_s: Each operator call blocks this long (a station cycle).
        kill_confirm_s: Window to confirm a kill token, s.
        clock: Monotonic clock for the kill window, s.
    """

    def __init__(
        self,
        n: int = 4,
        *,
        call_delay_s: float = 0.0,
        kill_confirm_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        side = max(1, math.ceil(math.sqrt(n)))
        self.vehicles = [
            _Vehicle(f"v{i + 1}", np.array([2.5 * (i % side), 2.5 * (i // side), 0.0]))
            for i in range(n)
        ]
        self.sequence = DEFAULT_SEQUENCE
        self.call_delay_s = call_delay_s
        self.kill_confirm_s = kill_confirm_s
        self._clock = clock
        self._lock = threading.Lock()
        self.calls: list[tuple[object, ...]] = []
        self.t_s = 0.0
        self.step = 0  # index of the next mission step
        self.phase = "ready: connect"
        self.paused = False
        self.reference_position = np.array([1.25, 1.25])
        self.reference_velocity = np.array([0.5, 0.0])
        self.events: list[InterlockEvent] = []
        self._kills: dict[str, tuple[str | None, float]] = {}
        self._snapshot: StationSnapshot | None = None
        self._publish()

    # ------------------------------------------------------------------ helpers

    def vehicle(self, vid: str) -> _Vehicle:
        for v in self.vehicles:
            if v.vid == vid:
                return v
        raise UnknownVehicle(vid, tuple(v.vid for v in self.vehicles))

    def _targets(self, vid: str | None) -> list[_Vehicle]:
        return list(self.vehicles) if vid is None else [self.vehicle(vid)]

    def _call(self, *record: object) -> None:
        if self.call_delay_s > 0.0:
            time.sleep(self.call_delay_s)  # the station applies it at its next cycle
        self.calls.append(record)

    def _event(self, vid: str | None, kind: str, action: Action, detail: str) -> None:
        self.events.append(InterlockEvent(self.t_s, vid, kind, action, detail))

    def _airborne(self, v: _Vehicle) -> bool:
        return v.status in ("taking-off", "flocking", "overridden", "landing")

    def _publish(self) -> None:
        positions = [v.position[:2] for v in self.vehicles if self._airborne(v)]
        sep = math.inf
        if len(positions) >= 2:
            p = np.array(positions)
            d = np.linalg.norm(p[:, None] - p[None, :], axis=-1)
            sep = float(d[np.triu_indices(len(p), k=1)].min())
        flocking = [v for v in self.vehicles if v.status == "flocking"]
        err = math.nan
        if flocking and self.phase in ("flock", "paused"):
            err = float(
                np.mean(
                    [np.linalg.norm(v.position[:2] - self.reference_position) for v in flocking]
                )
            )
        idx = [i for i, v in enumerate(self.vehicles) if v.status == "flocking"]
        edges = tuple(
            (a, b)
            for a in idx
            for b in idx
            if a < b
            and np.linalg.norm(self.vehicles[a].position[:2] - self.vehicles[b].position[:2]) <= 4.0
        )
        self._snapshot = StationSnapshot(
            t_s=self.t_s,
            mission="fake",
            phase="paused" if self.paused else self.phase,
            vehicles=tuple(
                VehicleSnapshot(
                    vehicle_id=v.vid,
                    status=v.status,
                    action=v.action,
                    mode=v.mode,
                    armed=v.armed,
                    landed=v.landed,
                    link_ok=v.link_ok,
                    battery_fraction=0.9,
                    pose_age_s=0.02 if v.link_ok else None,
                    position_enu_m=frozen_array(v.position),
                    velocity_enu_mps=frozen_array(v.velocity),
                    setpoint_velocity_enu_mps=None
                    if v.setpoint is None
                    else frozen_array(v.setpoint),
                )
                for v in self.vehicles
            ),
            reference_position_m=frozen_array(self.reference_position),
            reference_velocity_mps=frozen_array(self.reference_velocity),
            obstacles=(Obstacle(np.array([10.25, 1.75]), np.zeros(2), 1.5),),
            edges=edges,
            fence_polygon_m=frozen_array([[-8.0, -8.0], [31.2, -8.0], [31.2, 12.5], [-8.0, 12.5]]),
            r_sep_m=1.5,
            r_comm_m=4.0,
            min_separation_m=sep,
            tracking_error_m=err,
            iterations=3 if self.phase == "flock" else 0,
            residual=0.05,
            compute_ms=12.0,
            period_ms=100.0,
            fallbacks=0,
            missed_deadlines=0,
            events=tuple(self.events[-50:]),
        )

    # ------------------------------------------------------------------ simulation

    def tick(self, dt_s: float = 0.1) -> None:
        """Move every vehicle on by ``dt_s`` and publish."""
        with self._lock:
            self.t_s += dt_s
            flying = self.phase == "flock" and not self.paused
            if flying:
                self.reference_position = self.reference_position + dt_s * self.reference_velocity
            for v in self.vehicles:
                if v.status == "taking-off":
                    v.position[2] = min(v.position[2] + CLIMB_MPS * dt_s, TAKEOFF_ALTITUDE_M)
                    if v.position[2] >= TAKEOFF_ALTITUDE_M:
                        v.status = "flocking"
                elif v.status == "flocking":
                    v.velocity = np.array([*(self.reference_velocity if flying else (0, 0)), 0.0])
                    v.setpoint = v.velocity.copy()
                    v.position = v.position + dt_s * v.velocity
                elif v.status == "landing":
                    v.velocity = np.zeros(3)
                    v.position[2] = max(v.position[2] - CLIMB_MPS * dt_s, 0.0)
                    if v.landed:
                        v.status, v.armed, v.mode = "landed", False, "LAND"
            if self.phase == "takeoff" and all(v.status != "taking-off" for v in self.vehicles):
                self.phase = "ready: flock"
            if self.phase == "land" and all(not self._airborne(v) for v in self.vehicles):
                self.phase = "done"
            self._publish()

    def settle(self, steps: int = 100) -> None:
        """Tick until nothing is climbing or descending (at most ``steps`` ticks)."""
        for _ in range(steps):
            if all(v.status not in ("taking-off", "landing") for v in self.vehicles):
                return
            self.tick()

    # ------------------------------------------------------------------ OperatorControls

    def snapshot(self) -> StationSnapshot | None:
        return self._snapshot

    def proceed(self) -> None:
        self._call("proceed")
        with self._lock:
            if self.step >= len(self.sequence):
                raise RuntimeError("the mission has no step left")
            action = self.sequence[self.step]
            self.step += 1
            self.phase = action
            nxt = f"ready: {self.sequence[self.step]}" if self.step < len(self.sequence) else "done"
            if action == "connect":
                for v in self.vehicles:
                    v.link_ok, v.status = True, "connected"
                self.phase = nxt
            elif action == "prearm":
                self.phase = nxt
            elif action == "arm":
                for v in self.vehicles:
                    v.armed, v.mode, v.status = True, "GUIDED", "armed"
                self.phase = nxt
            elif action == "takeoff":
                for v in self.vehicles:
                    if v.status == "armed":
                        v.status = "taking-off"
            elif action == "land":
                for v in self.vehicles:
                    if self._airborne(v):
                        v.status, v.mode = "landing", "LAND"
            self._publish()

    def pause(self) -> None:
        self._call("pause")
        with self._lock:
            self.paused = True
            self._publish()

    def resume(self) -> None:
        self._call("resume")
        with self._lock:
            self.paused = False
            self._publish()

    def hold(self, vehicle_id: str) -> None:
        self._call("hold", vehicle_id)
        with self._lock:
            v = self.vehicle(vehicle_id)
            if v.status in ("flocking", "taking-off"):
                v.status, v.mode = "overridden", "BRAKE"
                v.velocity = np.zeros(3)
                v.setpoint = np.zeros(3)
            self._publish()

    def land(self, vehicle_id: str | None = None) -> None:
        self._call("land", vehicle_id)
        with self._lock:
            for v in self._targets(vehicle_id):
                if self._airborne(v):
                    v.status, v.mode = "landing", "LAND"
            self._publish()

    def request_estop(self, vehicle_id: str | None = None) -> None:
        self._call("request_estop", vehicle_id)
        with self._lock:
            for v in self._targets(vehicle_id):
                v.action = "LAND"
                if self._airborne(v):
                    v.status, v.mode = "landing", "LAND"
            self._event(
                vehicle_id,
                "estop",
                Action.LAND,
                f"operator emergency stop: LAND {vehicle_id or 'all'}",
            )
            self._publish()

    def request_kill(self, vehicle_id: str | None = None) -> str:
        self._call("request_kill", vehicle_id)
        with self._lock:
            self._targets(vehicle_id)  # unknown vehicle: raise
            token = secrets.token_hex(4)
            self._kills[token] = (vehicle_id, self._clock())
            return token

    def confirm_kill(self, token: str) -> None:
        self._call("confirm_kill", token)
        with self._lock:
            request = self._kills.pop(token, None)
            if request is None:
                raise KillRejected(token, "no such kill request (never issued, used or expired)")
            vehicle_id, requested_s = request
            age = self._clock() - requested_s
            if age > self.kill_confirm_s:
                raise KillRejected(token, f"requested {age:.2f} s ago")
            for v in self._targets(vehicle_id):
                v.action, v.status, v.armed, v.mode = "KILL", "killed", False, "KILLED"
                v.velocity = np.zeros(3)
                v.position[2] = 0.0
            self._event(
                vehicle_id, "kill", Action.KILL, f"operator kill confirmed: {vehicle_id or 'all'}"
            )
            self._publish()

    def set_reference_velocity(self, velocity_mps: FloatArray) -> None:
        velocity = np.asarray(velocity_mps, dtype=np.float64)
        self._call("set_reference_velocity", tuple(float(x) for x in velocity))
        with self._lock:
            if velocity.shape != (2,) or not np.all(np.isfinite(velocity)):
                raise ValueError(f"reference velocity must be 2 finite numbers, got {velocity}")
            speed = float(np.linalg.norm(velocity))
            if speed > MAX_SPEED_MPS:
                velocity = velocity * (MAX_SPEED_MPS / speed)
            self.reference_velocity = velocity
            self._publish()
