"""Replay of a flight log as station snapshots, and the replay timeline.

:class:`ReplaySource` turns a log from ``simulate`` or ``run`` into the
:class:`~groundstation.runtime.snapshot.StationSnapshot` the dashboard shows live:
the flock channels give positions, reference, obstacles, links and controller
statistics; a station log's ``/station/vehicles`` gives link, mode, armed, battery and
pose age, ``/station/interlocks`` the interlock events and ``/station/mission`` the
mission step. A simulator log has no station channels: its vehicles read as flocking,
armed, link up.

:class:`Timeline` is the play head: position, pause, speed (0.25×-8×) and seek. It is
pure: whoever owns it advances it by the wall time that passed.
"""

from __future__ import annotations

import bisect
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np

from groundstation.control.guarantee import Guarantees
from groundstation.control.types import FloatArray, Obstacle, frozen_array
from groundstation.log.mcap_log import FlightLog, iter_channel_messages, read_flight_log
from groundstation.runtime.gap import TOPIC_COST_GAP
from groundstation.runtime.records import (
    TOPIC_GUARANTEES,
    TOPIC_INTERLOCKS,
    TOPIC_MISSION,
    TOPIC_VEHICLES,
)
from groundstation.runtime.snapshot import StationSnapshot, VehicleSnapshot
from groundstation.safety.monitors import Action, InterlockEvent

SPEEDS: Final = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
"""Replay speeds, slowest first."""

EVENTS_SHOWN: Final = 50
"""Most recent interlock events carried by each replayed snapshot."""

_AIRBORNE_STATUSES: Final = frozenset(("taking-off", "flocking", "overridden", "landing"))


class Timeline:
    """The replay play head over [start_s, end_s] (owned by one thread).

    Args:
        start_s: First time of the log, s.
        end_s: Last time, s (>= start_s).
        playing: Start playing (else paused).
    """

    def __init__(self, start_s: float, end_s: float, *, playing: bool = True) -> None:
        self.start_s = float(start_s)
        self.end_s = max(float(end_s), self.start_s)
        self.position_s = self.start_s
        self.playing = playing
        self.speed = 1.0

    @property
    def fraction(self) -> float:
        """Position as a fraction of the log, 0..1."""
        span = self.end_s - self.start_s
        return 1.0 if span <= 0.0 else (self.position_s - self.start_s) / span

    def advance(self, wall_dt_s: float) -> float:
        """Move on by ``wall_dt_s`` × speed if playing; pauses at the end. Returns the position."""
        if self.playing and wall_dt_s > 0.0:
            self.position_s = min(self.position_s + self.speed * wall_dt_s, self.end_s)
            if self.position_s >= self.end_s:
                self.playing = False
        return self.position_s

    def toggle(self) -> bool:
        """Play or pause; playing again from the end restarts. Returns ``playing``."""
        self.playing = not self.playing
        if self.playing and self.position_s >= self.end_s:
            self.position_s = self.start_s
        return self.playing

    def seek(self, delta_s: float) -> float:
        """Jump by ``delta_s`` (clamped to the log). Returns the position."""
        return self.seek_to(self.position_s + delta_s)

    def seek_to(self, t_s: float) -> float:
        """Jump to ``t_s`` (clamped to the log). Returns the position."""
        self.position_s = min(max(float(t_s), self.start_s), self.end_s)
        return self.position_s

    def faster(self) -> float:
        """Next speed up (at most 8×). Returns the speed."""
        above = [s for s in SPEEDS if s > self.speed]
        self.speed = above[0] if above else SPEEDS[-1]
        return self.speed

    def slower(self) -> float:
        """Next speed down (at least 0.25×). Returns the speed."""
        below = [s for s in SPEEDS if s < self.speed]
        self.speed = below[-1] if below else SPEEDS[0]
        return self.speed


@dataclass(frozen=True, slots=True)
class VehicleFrame:
    """One ``/station/vehicles`` message.

    Attributes:
        t_s: Run time, s.
        vehicles: Every vehicle, in mission order (setpoints not logged: None).
    """

    t_s: float
    vehicles: tuple[VehicleSnapshot, ...]


def _vec3(values: Any) -> FloatArray | None:
    if values is None:
        return None
    arr = np.array([math.nan if v is None else float(v) for v in values], dtype=np.float64)
    padded = np.zeros(3)
    padded[: min(arr.size, 3)] = arr[:3]
    return frozen_array(padded)


def vehicle_from_payload(payload: Mapping[str, Any]) -> VehicleSnapshot:
    """A vehicle of a ``/station/vehicles`` message (see the station's ``_vehicle_payload``).

    Raises:
        KeyError, TypeError, ValueError: The payload is not a station vehicle.
    """
    battery = payload.get("battery")
    age = payload.get("pose_age_s")
    return VehicleSnapshot(
        vehicle_id=str(payload["id"]),
        status=str(payload.get("status", "")),
        action=str(payload.get("action", "NONE")),
        mode=str(payload.get("mode", "")),
        armed=bool(payload.get("armed", False)),
        landed=bool(payload.get("landed", False)),
        link_ok=bool(payload.get("link_ok", False)),
        battery_fraction=None if battery is None else float(battery),
        pose_age_s=None if age is None else float(age),
        position_enu_m=_vec3(payload.get("position")),
        velocity_enu_mps=_vec3(payload.get("velocity")),
        setpoint_velocity_enu_mps=None,
    )


def interlock_from_payload(t_s: float, payload: Mapping[str, Any]) -> InterlockEvent:
    """An ``/station/interlocks`` message as an event at run time ``t_s``.

    Raises:
        KeyError, TypeError: The payload is not an interlock event.
    """
    action_name = str(payload.get("action", "NONE"))
    action = Action[action_name] if action_name in Action.__members__ else Action.NONE
    vehicle = payload.get("vehicle")
    return InterlockEvent(
        time_s=t_s,
        vehicle_id=None if vehicle is None else str(vehicle),
        kind=str(payload.get("kind", "")),
        action=action,
        detail=str(payload.get("detail", "")),
    )


def _flock_weights(metadata: Mapping[str, str]) -> tuple[float, float]:
    try:
        params = json.loads(metadata.get("flock_params", "{}"))
        return float(params.get("q_position", 1.0)), float(params.get("q_velocity", 1.0))
    except (ValueError, TypeError, AttributeError):
        return 1.0, 1.0


def _metadata_float(log: FlightLog, key: str, default: float) -> float:
    value = log.metadata_float(key)
    return default if value is None or not math.isfinite(value) else value


class ReplaySource:
    """Station snapshots of a flight log at any time.

    Args:
        log: The flock channels.
        vehicle_frames: ``/station/vehicles`` messages in time order (empty for a
            simulator log).
        interlocks: ``/station/interlocks`` events in time order (``time_s`` is run time).
        mission_steps: (run time, text) of ``/station/mission`` in time order:
            ``"step <name>"`` starts a mission step, ``"pause"``/``"resume"`` the
            operator's pause; other texts (operator commands) are notes.
        fence_polygon_m: (k, 2) geofence to draw, or None (logs do not record it).
        name: Shown as the mission name; default the log's ``scenario``.
        cost_gaps: (run time, relative gap) of ``/controller/cost_gap`` in time order.
        guarantees: What held for the flight's numbers (``/station/guarantees``).
    """

    def __init__(
        self,
        log: FlightLog,
        *,
        vehicle_frames: Sequence[VehicleFrame] = (),
        interlocks: Sequence[InterlockEvent] = (),
        mission_steps: Sequence[tuple[float, str]] = (),
        fence_polygon_m: FloatArray | None = None,
        name: str | None = None,
        cost_gaps: Sequence[tuple[float, float]] = (),
        guarantees: Guarantees | None = None,
    ) -> None:
        self.log = log
        self._gaps = tuple(cost_gaps)
        self._gap_t = [t for t, _ in self._gaps]
        self._guarantee_lines = () if guarantees is None else tuple(guarantees.lines())
        self._frames = tuple(vehicle_frames)
        self._frame_t = [f.t_s for f in self._frames]
        self._events = tuple(interlocks)
        self._event_t = [e.time_s for e in self._events]
        self._steps = tuple(mission_steps)
        self._step_t = [t for t, _ in self._steps]
        self._fence = None if fence_polygon_m is None else frozen_array(fence_polygon_m)
        self.name = name or log.metadata.get("scenario", "replay")
        self.r_sep_m = _metadata_float(log, "r_sep_m", 1.0)
        self.r_comm_m = _metadata_float(log, "r_comm_m", 2.0 * self.r_sep_m)
        self.period_ms = 1e3 * _metadata_float(log, "sample_time_s", 0.1)
        self._sample_time_s = self.period_ms * 1e-3
        self._weights = _flock_weights(log.metadata)
        self._cache: tuple[int, int, int, int, StationSnapshot] | None = None
        self.min_separation_m, self.tracking_error_m = self._series()
        over = np.nan_to_num(np.asarray(log.compute_ms), nan=0.0) > self.period_ms
        self._missed = np.cumsum(over)

    @classmethod
    def from_path(
        cls, path: str | Path, *, fence_polygon_m: FloatArray | None = None
    ) -> ReplaySource:
        """Read a log: its flock channels and, if present, the station channels.

        Raises:
            LogFormatError: Not a flight log, or a damaged one.
            OSError: The file cannot be read.
        """
        log = read_flight_log(path)
        start_ns = int(log.metadata.get("log.start_time_ns", "0") or 0)
        frames: list[VehicleFrame] = []
        events: list[InterlockEvent] = []
        steps: list[tuple[float, str]] = []
        gaps: list[tuple[float, float]] = []
        promised: Guarantees | None = None
        topics = (TOPIC_VEHICLES, TOPIC_INTERLOCKS, TOPIC_MISSION, TOPIC_COST_GAP, TOPIC_GUARANTEES)
        for message in iter_channel_messages(path, topics):
            t_s = (message.log_time_ns - start_ns) * 1e-9
            payload = message.payload
            if not isinstance(payload, Mapping):
                continue
            if message.topic == TOPIC_VEHICLES:
                vehicles = tuple(vehicle_from_payload(v) for v in payload.get("vehicles", []))
                frames.append(VehicleFrame(float(payload.get("t", t_s)), vehicles))
            elif message.topic == TOPIC_INTERLOCKS:
                events.append(interlock_from_payload(t_s, payload))
            elif message.topic == TOPIC_COST_GAP:
                relative = payload.get("relative")
                gaps.append((t_s, math.nan if relative is None else float(relative)))
            elif message.topic == TOPIC_GUARANTEES:
                promised = _guarantees_from_payload(payload)
            else:
                steps.append((t_s, str(payload.get("text", ""))))
        return cls(
            log,
            vehicle_frames=frames,
            interlocks=events,
            mission_steps=steps,
            fence_polygon_m=fence_polygon_m,
            cost_gaps=sorted(gaps),
            guarantees=promised,
        )

    # ------------------------------------------------------------------ time

    @property
    def start_s(self) -> float:
        """Time of the first step, s."""
        return float(self.log.t_s[0])

    @property
    def end_s(self) -> float:
        """Time of the last step, s."""
        return float(self.log.t_s[-1])

    @property
    def has_station_channels(self) -> bool:
        """The log came from the station (``run``), not the simulator."""
        return bool(self._frames)

    def index_at(self, t_s: float) -> int:
        """Index of the last step at or before ``t_s`` (the first one before the log)."""
        i = int(np.searchsorted(self.log.t_s, t_s + 1e-9, side="right")) - 1
        return min(max(i, 0), self.log.n_steps - 1)

    def _frame_index(self, t_s: float) -> int:
        return bisect.bisect_right(self._frame_t, t_s + 1e-9) - 1

    # ------------------------------------------------------------------ series

    def _airborne(self, i: int) -> np.ndarray[Any, np.dtype[np.bool_]]:
        n = self.log.n
        if not self._frames:
            return np.ones(n, dtype=bool)
        j = self._frame_index(float(self.log.t_s[i]))
        if j < 0:
            return np.zeros(n, dtype=bool)
        vehicles = self._frames[j].vehicles
        return np.array([k < len(vehicles) and not vehicles[k].landed for k in range(n)])

    def _flocking(self, i: int) -> np.ndarray[Any, np.dtype[np.bool_]]:
        n = self.log.n
        if not self._frames:
            return np.ones(n, dtype=bool)
        j = self._frame_index(float(self.log.t_s[i]))
        if j < 0:
            return np.zeros(n, dtype=bool)
        vehicles = self._frames[j].vehicles
        return np.array([k < len(vehicles) and vehicles[k].status == "flocking" for k in range(n)])

    def _series(self) -> tuple[FloatArray, FloatArray]:
        log = self.log
        sep = np.full(log.n_steps, math.inf)
        err = np.full(log.n_steps, math.nan)
        qp, qv = self._weights
        for i in range(log.n_steps):
            q = np.asarray(log.position_m[i, :, :2])
            p = np.asarray(log.velocity_mps[i, :, :2])
            finite = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(p), axis=1)
            air = finite & self._airborne(i)
            if np.count_nonzero(air) >= 2:
                pts = q[air]
                d = np.linalg.norm(pts[:, None] - pts[None, :], axis=-1)
                sep[i] = float(d[np.triu_indices(len(pts), k=1)].min())
            flock = finite & self._flocking(i)
            if np.any(flock):
                dq = q[flock] - log.reference_position_m[i, :2]
                dp = p[flock] - log.reference_velocity_mps[i, :2]
                err[i] = float(np.mean(np.sqrt(qp * np.sum(dq**2, 1) + qv * np.sum(dp**2, 1))))
        return frozen_array(sep), frozen_array(err)

    def history(self, t_s: float, count: int) -> tuple[FloatArray, FloatArray]:
        """The last ``count`` samples up to ``t_s`` of min separation and tracking error."""
        i = self.index_at(t_s) + 1
        lo = max(i - max(int(count), 1), 0)
        return self.min_separation_m[lo:i], self.tracking_error_m[lo:i]

    # ------------------------------------------------------------------ snapshots

    def _vehicles(self, i: int) -> tuple[VehicleSnapshot, ...]:
        log = self.log
        t = float(log.t_s[i])
        j = self._frame_index(t)
        out = []
        for k in range(log.n):
            q = np.asarray(log.position_m[i, k])
            v = np.asarray(log.velocity_mps[i, k])
            u = np.asarray(log.input_mps2[i, k])
            planned = v[:2] + self._sample_time_s * u[:2]  # the velocity setpoint (3)
            setpoint = _vec3(planned) if np.all(np.isfinite(planned)) else None
            if j >= 0 and k < len(self._frames[j].vehicles):
                frame = self._frames[j].vehicles[k]
                if frame.position_enu_m is None and np.all(np.isfinite(q)):
                    frame = replace(frame, position_enu_m=_vec3(q), velocity_enu_mps=_vec3(v))
                flocking = frame.status == "flocking"
                out.append(replace(frame, setpoint_velocity_enu_mps=setpoint if flocking else None))
            else:
                out.append(
                    VehicleSnapshot(
                        vehicle_id=f"v{k}",
                        status="flocking" if not self._frames else "idle",
                        action="NONE",
                        mode="sim" if not self._frames else "",
                        armed=not self._frames,
                        landed=bool(self._frames),
                        link_ok=not self._frames,
                        battery_fraction=None,
                        pose_age_s=0.0 if not self._frames else None,
                        position_enu_m=_vec3(q) if np.all(np.isfinite(q)) else None,
                        velocity_enu_mps=_vec3(v) if np.all(np.isfinite(v)) else None,
                        setpoint_velocity_enu_mps=setpoint if not self._frames else None,
                    )
                )
        return tuple(out)

    def _phase(self, t_s: float) -> str:
        if not self._steps:
            return "flock"
        j = bisect.bisect_right(self._step_t, t_s + 1e-9)
        phase, paused = "connect", False
        for _, text in self._steps[:j]:
            if text.startswith("step "):
                phase = text.removeprefix("step ").strip()
            elif text in ("pause", "resume"):
                paused = text == "pause"
        return "paused" if paused else phase

    def _gap_at(self, t_s: float) -> float:
        g = bisect.bisect_right(self._gap_t, t_s + 1e-9)
        return self._gaps[g - 1][1] if g else math.nan

    def notes(self, t_s: float) -> list[tuple[float, str]]:
        """(run time, text) of the station's mission messages up to ``t_s`` (last 50)."""
        j = bisect.bisect_right(self._step_t, t_s + 1e-9)
        return list(self._steps[max(j - EVENTS_SHOWN, 0) : j])

    def snapshot_at(self, t_s: float) -> StationSnapshot:
        """The station as logged at the last step at or before ``t_s``.

        The same object is returned while nothing changes (step, vehicle frame,
        events, mission step), so a viewer can skip redrawing by identity.
        """
        i = self.index_at(t_s)
        j = self._frame_index(t_s)
        e = bisect.bisect_right(self._event_t, t_s + 1e-9)
        s = bisect.bisect_right(self._step_t, t_s + 1e-9)
        if self._cache is not None and self._cache[:4] == (i, j, e, s):
            return self._cache[4]
        log = self.log
        obstacles = tuple(
            Obstacle(
                log.obstacle_position_m[i, o, :2],
                log.obstacle_velocity_mps[i, o, :2],
                float(log.obstacle_radius_m[o]),
            )
            for o in range(log.n_obstacles)
        )
        snapshot = StationSnapshot(
            t_s=float(log.t_s[i]),
            mission=self.name,
            phase=self._phase(t_s),
            vehicles=self._vehicles(i),
            reference_position_m=frozen_array(log.reference_position_m[i, :2]),
            reference_velocity_mps=frozen_array(log.reference_velocity_mps[i, :2]),
            obstacles=obstacles,
            edges=log.edges[i],
            fence_polygon_m=self._fence,
            r_sep_m=self.r_sep_m,
            r_comm_m=self.r_comm_m,
            min_separation_m=float(self.min_separation_m[i]),
            tracking_error_m=float(self.tracking_error_m[i]),
            iterations=int(log.iterations[i]),
            residual=float(log.residual[i]),
            compute_ms=float(log.compute_ms[i]),
            period_ms=self.period_ms,
            fallbacks=int(log.fallbacks[i]),
            missed_deadlines=int(self._missed[i]),
            events=self._events[max(e - EVENTS_SHOWN, 0) : e],
            separation_bound_m=float(log.separation_bound_m[i]),
            filter_changed=int(log.filter_changed[i]),
            filter_kept=int(log.filter_kept[i]),
            cost_gap=self._gap_at(float(log.t_s[i])),
            guarantees=self._guarantee_lines,
        )
        self._cache = (i, j, e, s, snapshot)
        return snapshot


def _guarantees_from_payload(payload: Mapping[str, Any]) -> Guarantees | None:
    """The guarantees a station logged, or None if the record is not one (old or odd)."""
    try:
        return Guarantees(**{name: payload[name] for name in Guarantees.__dataclass_fields__})
    except (KeyError, TypeError):
        return None


__all__ = [
    "SPEEDS",
    "ReplaySource",
    "Timeline",
    "VehicleFrame",
    "interlock_from_payload",
    "vehicle_from_payload",
]
