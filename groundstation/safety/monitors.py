"""Safety interlocks: monitors that watch the flock and latch an action per vehicle.

The runtime calls :meth:`SafetySupervisor.evaluate` every control period with a
snapshot of every vehicle, passes every outgoing setpoint through
:func:`~groundstation.safety.choke.choke` and reports the result with
:meth:`SafetySupervisor.record_setpoint`, and obeys :meth:`SafetySupervisor.action`:

=========  ==================================================================
``NONE``   fly normally under flock control.
``HOLD``   leave the flock's motion and hover where it is, gently; wait for the
           operator (who may land it). The others treat it as a static obstacle.
``BRAKE``  stop now, in v̄/ū like every braking vehicle (:mod:`.stop`), and hover.
``LAND``   land in place (the autopilot's LAND mode).
``KILL``   stop the motors, in flight too.
=========  ==================================================================

A vehicle's latched action only ever rises: once braked it is out of the flock for
the rest of the mission, whatever happens next. An ongoing condition is reported
once when it starts, again if it escalates (a predicted fence breach that becomes a
real one), and again if it ends and later starts anew; the battery conditions never
end (a battery does not recharge in flight, and a voltage-based fraction that
flickers around a threshold under load must not flood the log).

Everything here is pure: time is a parameter (station monotonic seconds), nothing
sleeps, and the supervisor has one owner (the runtime's control thread).
"""

from __future__ import annotations

import enum
import math
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from bridges.base import FlightMode, FloatArray, Pose, Telemetry
from groundstation.safety.choke import ChokeResult
from groundstation.safety.errors import KillRejected, SafetyError, UnknownVehicle
from groundstation.safety.fence import Geofence


class Action(enum.IntEnum):
    """What the station does with a vehicle, ordered by severity (see the module doc)."""

    NONE = 0
    HOLD = 1
    BRAKE = 2
    LAND = 3
    KILL = 4


KINDS: tuple[str, ...] = (
    "geofence",
    "separation",
    "pose_loss",
    "link_loss",
    "battery_low",
    "battery_critical",
    "controller_failure",
    "control_mode",
    "estop",
    "kill",
    "prearm",
    "setpoint_clamped",
    "setpoint_replaced",
)

# The monitors run by evaluate(), in the order their events are listed.
_MONITORED = (
    "link_loss",
    "pose_loss",
    "geofence",
    "separation",
    "controller_failure",
    "control_mode",
    "battery_critical",
    "battery_low",
)
_STICKY = frozenset({"battery_low", "battery_critical"})

DEFAULT_ACTIONS: Mapping[str, Action] = MappingProxyType(
    {
        # Predicted to leave the fence within fence_lookahead_s: stop before the wall.
        # Measured outside the fence always escalates to at least LAND.
        "geofence": Action.BRAKE,
        # Measured separation below the physical minimum: the MPC has already failed to
        # keep them apart; stop both rather than land one onto the other.
        "separation": Action.BRAKE,
        # No position: the station cannot steer it; the autopilot lands in place.
        "pose_loss": Action.LAND,
        # The station cannot command it; its own failsafe should land it, and the
        # runtime lands it if the link comes back. It is also marked lost.
        "link_loss": Action.LAND,
        # 30 % leaves a reserve for an operator-chosen landing; an automatic landing in
        # the middle of the flock would descend through the others' space.
        "battery_low": Action.HOLD,
        "battery_critical": Action.LAND,
        # No (valid) controller output: hover in place; the operator decides.
        "controller_failure": Action.BRAKE,
        # Not in the mode that obeys setpoints (GUIDED / OFFBOARD): a pilot took over, an
        # autopilot failsafe (RTL, LAND, PX4's OFFBOARD loss) or another ground station
        # switched it, or PX4 stayed in AUTO.LOITER after its takeoff. The station
        # cannot steer it: it leaves the flock, and the others treat it as an obstacle
        # where it is measured. The vehicle itself is told nothing (no mode command): a
        # mode command would fight the pilot or cancel the autopilot's own failsafe.
        # BRAKE only streams a hover at its current position, which it ignores unless
        # it comes back to GUIDED, and then it stops there instead of flying a stale
        # flock command.
        "control_mode": Action.BRAKE,
        "estop": Action.LAND,
        "kill": Action.KILL,
        # Reports, not interlocks.
        "prearm": Action.NONE,
        "setpoint_clamped": Action.NONE,
        # The controller produced NaN/inf: the choke already sent a hover; stop it.
        "setpoint_replaced": Action.BRAKE,
    }
)


def _positive(name: str, value: object, *, allow_zero: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"InterlockConfig.{name} must be a number, got {value!r}")
    if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"InterlockConfig.{name} must be finite and {bound}, got {value!r}")


@dataclass(frozen=True, slots=True)
class InterlockConfig:
    """Thresholds and actions of the interlocks.

    Attributes:
        pose_timeout_s: A flying vehicle whose pose is older than this has lost its pose.
        link_timeout_s: No heartbeat for longer than this is a lost link.
        battery_low_fraction: Below this remaining charge, ``battery_low``.
        battery_critical_fraction: Below this, ``battery_critical`` (< low).
        min_separation_m: Measured distance between two airborne vehicles below which
            both get the ``separation`` action (poses no older than ``pose_timeout_s``:
            an older one is where a lost vehicle was, not where it is).
        controller_timeout_s: No controller result for longer than this is a failure.
        infeasible_limit: This many consecutive fallback/infeasible steps is a failure.
        fence_lookahead_s: The predicted position p + v·lookahead must stay inside the
            fence (0 checks the measured position only).
        kill_confirm_s: A kill request must be confirmed within this window.
        mode_timeout_s: A vehicle the station steers with setpoints that shows another
            mode than GUIDED for longer than this is out of control (``control_mode``);
            0: from the first heartbeat that shows it.
        clamped_report_interval_s: At most one ``setpoint_clamped`` (and one
            ``setpoint_replaced``) event per vehicle per this interval.
        actions: Action per kind; kinds not given keep :data:`DEFAULT_ACTIONS`. Stored
            as a read-only mapping of every kind. ``geofence`` is the action for a
            predicted breach; a measured position outside the fence gets
            ``max(LAND, actions["geofence"])``.

    Raises:
        ValueError: On a non-positive or non-finite threshold, low <= critical, an
            unknown kind, a value that is not an :class:`Action`, or ``kill`` not KILL.
    """

    pose_timeout_s: float = 0.5
    link_timeout_s: float = 2.0
    battery_low_fraction: float = 0.30
    battery_critical_fraction: float = 0.15
    min_separation_m: float = 0.5
    controller_timeout_s: float = 0.5
    infeasible_limit: int = 10
    fence_lookahead_s: float = 1.0
    kill_confirm_s: float = 5.0
    clamped_report_interval_s: float = 1.0
    mode_timeout_s: float = 0.0
    actions: Mapping[str, Action] = field(default_factory=lambda: DEFAULT_ACTIONS)

    def __post_init__(self) -> None:
        for name in (
            "pose_timeout_s",
            "link_timeout_s",
            "battery_low_fraction",
            "battery_critical_fraction",
            "min_separation_m",
            "controller_timeout_s",
            "kill_confirm_s",
            "clamped_report_interval_s",
        ):
            _positive(name, getattr(self, name))
        _positive("fence_lookahead_s", self.fence_lookahead_s, allow_zero=True)
        _positive("mode_timeout_s", self.mode_timeout_s, allow_zero=True)
        if isinstance(self.infeasible_limit, bool) or not isinstance(self.infeasible_limit, int):
            raise ValueError(
                f"InterlockConfig.infeasible_limit must be an int, got {self.infeasible_limit!r}"
            )
        if self.infeasible_limit < 1:
            raise ValueError(
                f"InterlockConfig.infeasible_limit must be >= 1, got {self.infeasible_limit}"
            )
        if self.battery_low_fraction >= 1.0:
            raise ValueError(
                f"InterlockConfig.battery_low_fraction must be < 1, got {self.battery_low_fraction}"
            )
        if not self.battery_low_fraction > self.battery_critical_fraction:
            raise ValueError(
                "InterlockConfig.battery_low_fraction "
                f"({self.battery_low_fraction}) must be above battery_critical_fraction "
                f"({self.battery_critical_fraction})"
            )
        merged = dict(DEFAULT_ACTIONS)
        for kind, action in self.actions.items():
            if kind not in KINDS:
                raise ValueError(
                    f"InterlockConfig.actions: unknown kind {kind!r} (known: {', '.join(KINDS)})"
                )
            if not isinstance(action, Action):
                raise ValueError(
                    f"InterlockConfig.actions[{kind!r}] must be an Action, got {action!r}"
                )
            merged[kind] = action
        if merged["kill"] is not Action.KILL:
            raise ValueError("InterlockConfig.actions['kill'] must be Action.KILL")
        object.__setattr__(self, "actions", MappingProxyType(merged))


@dataclass(frozen=True, slots=True)
class InterlockEvent:
    """One interlock that fired (or one operator command).

    Attributes:
        time_s: Station monotonic time, s.
        vehicle_id: The vehicle, or None for the whole flock.
        kind: One of :data:`KINDS`.
        action: What the station does about it (latched).
        detail: Human-readable, with numbers and units.
    """

    time_s: float
    vehicle_id: str | None
    kind: str
    action: Action
    detail: str


@dataclass(frozen=True, slots=True)
class ControllerHealth:
    """How a vehicle's controller is doing.

    Attributes:
        last_result_s: Station time of its last controller result, or None if none yet.
        error: The exception text if its worker raised, else None.
        fallback_streak: Consecutive steps with an infeasible QP / fallback input.
    """

    last_result_s: float | None
    error: str | None
    fallback_streak: int


@dataclass(frozen=True, slots=True)
class VehicleView:
    """Everything the supervisor looks at for one vehicle at one step.

    Attributes:
        telemetry: The bridge's latest snapshot.
        controller: Its controller's health.
        flying: The mission considers it airborne and under flock control.
        controlled: Its flock controller is meant to be producing results (it flocks and
            the flock is not paused); only then is the controller's health checked.
            Without a result yet, its timeout runs from when this last became true.
        steered: The station steers it with setpoints (flocking, braking, holding on
            velocity setpoints), so it must be in the mode that obeys them
            (``FlightMode.GUIDED``: ArduCopter GUIDED, PX4 OFFBOARD); checked only while
            ``flying``.
    """

    telemetry: Telemetry
    controller: ControllerHealth
    flying: bool
    controlled: bool = True
    steered: bool = False


@dataclass(frozen=True, slots=True)
class _Condition:
    kind: str
    level: int  # escalation stage within the kind (geofence: 0 predicted, 1 breached)
    action: Action
    detail: str


def _fmt_position(p: FloatArray) -> str:
    return f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m"


def _frame_problem(vehicle_id: str, tel: Telemetry, start: FloatArray | None) -> str:
    why = (
        "no EKF origin reported yet (GPS_GLOBAL_ORIGIN)"
        if tel.ekf_origin is None
        else f"EKF origin {tel.ekf_origin}, but no world origin"
    )
    expected = (
        "" if start is None else f"; the mission expects it at ({start[0]:.2f}, {start[1]:.2f}) m"
    )
    return f"{vehicle_id}: where it is in the world frame is not known: {why}{expected}"


def _start_problem(position_enu_m: FloatArray, start: FloatArray, tolerance_m: float) -> str | None:
    offset = float(np.hypot(position_enu_m[0] - start[0], position_enu_m[1] - start[1]))
    if offset <= tolerance_m:
        return None
    return (
        f"at ({position_enu_m[0]:.2f}, {position_enu_m[1]:.2f}) m in the world frame, "
        f"{offset:.2f} m from where the mission expects it ({start[0]:.2f}, {start[1]:.2f}) m "
        f"(start_tolerance_m = {tolerance_m:g} m): it stands elsewhere, or its EKF origin "
        "is not where the world frame assumes"
    )


def pose_finite(pose: Pose) -> bool:
    """Whether a pose's position, velocity and time are all finite."""
    return bool(
        np.all(np.isfinite(pose.position_enu_m))
        and np.all(np.isfinite(pose.velocity_enu_mps))
        and math.isfinite(pose.time_s)
    )


def _usable_fraction(value: float | None) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return float(value)


class SafetySupervisor:
    """Runs every interlock and latches one action per vehicle.

    Not thread-safe: one owner (the runtime's control loop) calls every method.

    Args:
        config: Thresholds and actions.
        fence: The geofence, or None for none.
        vehicle_ids: Every vehicle of the mission (unique).

    Raises:
        ValueError: If ``vehicle_ids`` is empty or has duplicates.
    """

    def __init__(
        self, config: InterlockConfig, fence: Geofence | None, vehicle_ids: Sequence[str]
    ) -> None:
        ids = tuple(vehicle_ids)
        if not ids:
            raise ValueError("SafetySupervisor needs at least one vehicle")
        if len(set(ids)) != len(ids):
            raise ValueError(f"SafetySupervisor: duplicate vehicle ids in {ids}")
        self._config = config
        self._fence = fence
        self._ids = ids
        self._latched: dict[str, Action] = dict.fromkeys(ids, Action.NONE)
        self._cause: dict[str, InterlockEvent | None] = dict.fromkeys(ids)
        self._lost: dict[str, bool] = dict.fromkeys(ids, False)
        # (vehicle, kind) -> highest level reported while the condition lasts.
        self._active: dict[tuple[str, str], int] = {}
        self._controlled_since: dict[str, float] = {}
        self._disobeying_since: dict[str, float] = {}
        self._kill_requests: dict[str, tuple[str | None, float]] = {}
        # (vehicle, kind) -> (time of the last report, setpoints not reported since).
        self._setpoint_reports: dict[tuple[str, str], tuple[float, int]] = {}
        self._prearm_keys: frozenset[tuple[str | None, str]] = frozenset()
        self._history: list[InterlockEvent] = []

    # ------------------------------------------------------------------ queries

    @property
    def config(self) -> InterlockConfig:
        """The configuration it was built with."""
        return self._config

    @property
    def vehicle_ids(self) -> tuple[str, ...]:
        """Every vehicle it supervises, in order."""
        return self._ids

    def action(self, vehicle_id: str) -> Action:
        """The latched action of a vehicle (NONE = fly normally)."""
        self._check_vehicle(vehicle_id)
        return self._latched[vehicle_id]

    def cause(self, vehicle_id: str) -> InterlockEvent | None:
        """The event that raised the vehicle's latched action to its level, if any."""
        self._check_vehicle(vehicle_id)
        return self._cause[vehicle_id]

    def lost(self, vehicle_id: str) -> bool:
        """Whether, at the last :meth:`evaluate`, its link or its pose was lost.

        A lost vehicle cannot be steered by the station and its position is not known
        to be current: the others must treat it as an obstacle. Unlike :meth:`action`,
        this is the current state, not latched.
        """
        self._check_vehicle(vehicle_id)
        return self._lost[vehicle_id]

    def events(self) -> tuple[InterlockEvent, ...]:
        """Every event so far, in order."""
        return tuple(self._history)

    # ------------------------------------------------------------------ monitors

    def evaluate(self, now_s: float, views: Mapping[str, VehicleView]) -> list[InterlockEvent]:
        """Run every monitor on one snapshot of the flock.

        Every supervised vehicle should have a view; a missing one counts as a lost
        link (the runtime has no telemetry for it). Flying vehicles are checked for
        link, pose, geofence (on p + v·lookahead), separation, controller and battery;
        the others for link and battery only. Separation is checked between every pair
        of airborne vehicles (flying, or armed and not landed) with a finite pose no
        older than ``pose_timeout_s``.

        Args:
            now_s: Station monotonic time, s.
            views: Vehicle id -> its view.

        Returns:
            The events that are new at this step (also appended to :meth:`events`).

        Raises:
            SafetyError: On a non-finite time, an unknown vehicle id, or a view whose
                telemetry names another vehicle.
        """
        self._check_time(now_s)
        for vehicle_id, view in views.items():
            self._check_vehicle(vehicle_id)
            if view.telemetry.vehicle_id != vehicle_id:
                raise SafetyError(
                    f"view for {vehicle_id!r} carries telemetry of {view.telemetry.vehicle_id!r}"
                )
        found: dict[str, dict[str, _Condition]] = {v: {} for v in self._ids}
        for vehicle_id in self._ids:
            maybe_view = views.get(vehicle_id)
            if maybe_view is not None and maybe_view.flying and maybe_view.controlled:
                self._controlled_since.setdefault(vehicle_id, now_s)
            else:
                self._controlled_since.pop(vehicle_id, None)
            if maybe_view is None or not (maybe_view.flying and maybe_view.steered):
                self._disobeying_since.pop(vehicle_id, None)
            for found_condition in self._vehicle_conditions(now_s, vehicle_id, maybe_view):
                found[vehicle_id][found_condition.kind] = found_condition
        for vehicle_id, found_condition in self._separation_conditions(now_s, views):
            found[vehicle_id][found_condition.kind] = found_condition

        new: list[InterlockEvent] = []
        for vehicle_id in self._ids:
            here = found[vehicle_id]
            self._lost[vehicle_id] = "link_loss" in here or "pose_loss" in here
            for kind in _MONITORED:
                key = (vehicle_id, kind)
                condition = here.get(kind)
                if condition is None:
                    if kind not in _STICKY:
                        self._active.pop(key, None)
                    continue
                reported = self._active.get(key)
                if reported is not None and condition.level <= reported:
                    continue
                self._active[key] = condition.level
                new.append(
                    self._emit(
                        InterlockEvent(now_s, vehicle_id, kind, condition.action, condition.detail)
                    )
                )
        return new

    def _vehicle_conditions(
        self, now_s: float, vehicle_id: str, view: VehicleView | None
    ) -> list[_Condition]:
        cfg = self._config
        out: list[_Condition] = []

        def add(kind: str, detail: str, *, level: int = 0, action: Action | None = None) -> None:
            act = cfg.actions[kind] if action is None else action
            out.append(_Condition(kind, level, act, f"{vehicle_id}: {detail}"))

        if view is None:
            add("link_loss", "no telemetry from its bridge")
            return out
        tel = view.telemetry

        link = self._link_problem(now_s, tel)
        if link is not None:
            add("link_loss", link)

        battery = _usable_fraction(tel.battery_fraction)
        if battery is not None:
            if battery < cfg.battery_critical_fraction:
                add(
                    "battery_critical",
                    f"battery {battery:.1%} (critical below {cfg.battery_critical_fraction:.1%})",
                )
            if battery < cfg.battery_low_fraction:
                add(
                    "battery_low",
                    f"battery {battery:.1%} (low below {cfg.battery_low_fraction:.1%})",
                )

        if not view.flying:
            return out

        pose = tel.pose
        pose_problem = self._pose_problem(now_s, pose, cfg.pose_timeout_s, "timeout")
        if pose_problem is not None:
            add("pose_loss", pose_problem)
        if self._fence is not None and pose is not None and pose_finite(pose):
            fence_condition = self._fence_condition(pose)
            if fence_condition is not None:
                level, action, detail = fence_condition
                add("geofence", detail, level=level, action=action)

        controller = self._controller_problems(now_s, vehicle_id, view) if view.controlled else []
        if controller:
            add("controller_failure", "; ".join(controller))
        mode = self._mode_problem(now_s, vehicle_id, view) if link is None else None
        if mode is not None:
            add("control_mode", mode)
        return out

    def _mode_problem(self, now_s: float, vehicle_id: str, view: VehicleView) -> str | None:
        """Why a steered vehicle does not obey its setpoints, once it has shown another
        mode than GUIDED for ``mode_timeout_s``; None while it obeys."""
        tel = view.telemetry
        if not view.steered or tel.mode is FlightMode.GUIDED:
            self._disobeying_since.pop(vehicle_id, None)
            return None
        since = self._disobeying_since.setdefault(vehicle_id, now_s)
        timeout = self._config.mode_timeout_s
        if now_s - since < timeout:
            return None
        lasting = f" for {now_s - since:.2f} s (timeout {timeout:.2f} s)" if timeout > 0 else ""
        return (
            f"in {tel.mode_name}, not in the mode that obeys setpoints (GUIDED / OFFBOARD)"
            f"{lasting}: it ignores the station's setpoints"
        )

    def _link_problem(self, now_s: float, tel: Telemetry) -> str | None:
        heartbeat = tel.last_heartbeat_s
        if heartbeat is None:
            return "no heartbeat yet"
        age = now_s - heartbeat
        if age > self._config.link_timeout_s:
            return f"no heartbeat for {age:.2f} s (timeout {self._config.link_timeout_s:.2f} s)"
        if not tel.link_ok:
            return f"bridge reports the link down (last heartbeat {age:.2f} s ago)"
        return None

    @staticmethod
    def _pose_problem(now_s: float, pose: Pose | None, max_age_s: float, word: str) -> str | None:
        if pose is None:
            return "no pose"
        if not pose_finite(pose):
            return (
                f"non-finite pose (position {pose.position_enu_m}, "
                f"velocity {pose.velocity_enu_mps} m/s)"
            )
        age = now_s - pose.time_s
        if age > max_age_s:
            return f"pose {age:.2f} s old ({word} {max_age_s:.2f} s)"
        return None

    def _fence_condition(self, pose: Pose) -> tuple[int, Action, str] | None:
        fence = self._fence
        assert fence is not None
        cfg = self._config
        p = pose.position_enu_m
        now_inside = fence.distance_inside_m(p)
        if now_inside < 0.0:
            action = max(Action.LAND, cfg.actions["geofence"])
            return 1, action, f"{-now_inside:.2f} m outside the fence at {_fmt_position(p)}"
        predicted = p + pose.velocity_enu_mps * cfg.fence_lookahead_s
        ahead_inside = fence.distance_inside_m(predicted)
        if ahead_inside < 0.0:
            speed = float(np.linalg.norm(pose.velocity_enu_mps))
            return (
                0,
                cfg.actions["geofence"],
                f"predicted {-ahead_inside:.2f} m outside the fence in "
                f"{cfg.fence_lookahead_s:.1f} s at {_fmt_position(predicted)} "
                f"(now {now_inside:.2f} m inside, speed {speed:.2f} m/s)",
            )
        return None

    def _controller_problems(self, now_s: float, vehicle_id: str, view: VehicleView) -> list[str]:
        cfg = self._config
        health = view.controller
        problems = []
        if health.error is not None:
            problems.append(f"controller raised: {health.error}")
        if health.last_result_s is None:
            age = now_s - self._controlled_since[vehicle_id]
            if age > cfg.controller_timeout_s:
                problems.append(
                    f"no controller result {age:.2f} s after joining the flock "
                    f"(timeout {cfg.controller_timeout_s:.2f} s)"
                )
        else:
            age = now_s - health.last_result_s
            if age > cfg.controller_timeout_s:
                problems.append(
                    f"no controller result for {age:.2f} s "
                    f"(timeout {cfg.controller_timeout_s:.2f} s)"
                )
        if health.fallback_streak >= cfg.infeasible_limit:
            problems.append(
                f"{health.fallback_streak} consecutive fallback steps "
                f"(limit {cfg.infeasible_limit})"
            )
        return problems

    def _separation_conditions(
        self, now_s: float, views: Mapping[str, VehicleView]
    ) -> list[tuple[str, _Condition]]:
        cfg = self._config
        ids: list[str] = []
        positions: list[FloatArray] = []
        for vehicle_id in self._ids:
            view = views.get(vehicle_id)
            if view is None:
                continue
            tel = view.telemetry
            airborne = view.flying or (tel.armed and not tel.landed)
            pose = tel.pose
            # A pose the pose-loss monitor would refuse (none, non-finite, too old) is not
            # where the vehicle is: it is left out, as that monitor acts on the vehicle.
            if (
                airborne
                and pose is not None
                and self._pose_problem(now_s, pose, cfg.pose_timeout_s, "") is None
            ):
                ids.append(vehicle_id)
                positions.append(pose.position_enu_m)
        out = []
        for vehicle_id, distance, other in _closest_pairs(ids, positions):
            if distance < cfg.min_separation_m:
                out.append(
                    (
                        vehicle_id,
                        _Condition(
                            "separation",
                            0,
                            cfg.actions["separation"],
                            f"{vehicle_id}: {distance:.2f} m from {other} "
                            f"(min {cfg.min_separation_m:.2f} m)",
                        ),
                    )
                )
        return out

    # ------------------------------------------------------------------ operator

    def estop(self, now_s: float, vehicle_id: str | None = None) -> list[InterlockEvent]:
        """Emergency stop: land one vehicle, or all of them (``vehicle_id=None``).

        Every call is an operator command and is recorded, even if repeated.
        """
        self._check_time(now_s)
        target = self._target(vehicle_id)
        action = self._config.actions["estop"]
        detail = f"operator emergency stop: {action.name} {target}"
        return [self._emit(InterlockEvent(now_s, vehicle_id, "estop", action, detail))]

    def request_kill(self, now_s: float, vehicle_id: str | None = None) -> str:
        """Ask to stop the motors of one vehicle (or all): nothing happens yet.

        Returns:
            A token to pass to :meth:`confirm_kill` within ``kill_confirm_s``.
        """
        self._check_time(now_s)
        self._target(vehicle_id)
        self._drop_expired_kills(now_s)
        token = secrets.token_hex(4)
        while token in self._kill_requests:
            token = secrets.token_hex(4)
        self._kill_requests[token] = (vehicle_id, now_s)
        return token

    def confirm_kill(self, now_s: float, token: str) -> list[InterlockEvent]:
        """Second confirmation of a kill request: latch KILL. A token works once.

        Raises:
            KillRejected: If the token was never issued, was already used, or was
                requested more than ``kill_confirm_s`` ago (or in the future).
        """
        self._check_time(now_s)
        request = self._kill_requests.pop(token, None)
        if request is None:
            raise KillRejected(token, "no such kill request (never issued, used or expired)")
        vehicle_id, requested_s = request
        age = now_s - requested_s
        window = self._config.kill_confirm_s
        target = self._target(vehicle_id)
        if age < 0.0 or age > window:
            raise KillRejected(
                token,
                f"the request to kill {target} was made {age:.2f} s ago "
                f"(confirm within {window:.2f} s)",
            )
        self._drop_expired_kills(now_s)
        detail = (
            f"operator kill confirmed {age:.2f} s after the request: stop the motors of {target}"
        )
        return [self._emit(InterlockEvent(now_s, vehicle_id, "kill", Action.KILL, detail))]

    def record_setpoint(
        self, now_s: float, vehicle_id: str, result: ChokeResult
    ) -> list[InterlockEvent]:
        """Report what the choke point did with a vehicle's setpoint.

        A clamped or replaced setpoint is reported at most once per vehicle and kind
        per ``clamped_report_interval_s``; a report says how many went unreported since
        the previous one. The first replaced setpoint always latches its action.
        """
        self._check_time(now_s)
        self._check_vehicle(vehicle_id)
        if result.replaced:
            kind, verb = "setpoint_replaced", "replaced by hover"
        elif result.clamped:
            kind, verb = "setpoint_clamped", "clamped"
        else:
            return []
        key = (vehicle_id, kind)
        last = self._setpoint_reports.get(key)
        if last is not None and now_s - last[0] < self._config.clamped_report_interval_s:
            self._setpoint_reports[key] = (last[0], last[1] + 1)
            return []
        detail = f"{vehicle_id}: setpoint {verb}: {result.reason}"
        if last is not None and last[1]:
            detail += f" (and {last[1]} more since {now_s - last[0]:.1f} s ago)"
        self._setpoint_reports[key] = (now_s, 0)
        action = self._config.actions[kind]
        return [self._emit(InterlockEvent(now_s, vehicle_id, kind, action, detail))]

    def prearm(
        self,
        now_s: float,
        views: Mapping[str, VehicleView],
        *,
        max_pose_age_s: float | None = None,
        starts_enu_m: Mapping[str, FloatArray] | None = None,
        start_tolerance_m: float = math.inf,
    ) -> list[str]:
        """Problems that forbid arming the flock; an empty list means ready.

        One string per problem, naming the vehicle(s): no telemetry, link not ok, its
        place in the world frame not known yet (a MAVLink vehicle without an EKF origin),
        no or old (or non-finite) pose, farther than ``start_tolerance_m`` from where
        the mission expects it (horizontally: a vehicle that booted somewhere else, or a
        wrong world frame), outside the fence horizontally or above its ceiling (a
        vehicle on the ground may be below the floor), battery below the low threshold,
        an interlock already latched, two vehicles closer than ``min_separation_m``.
        New problems are also recorded as ``prearm`` events.

        Args:
            now_s: Station monotonic time, s.
            views: Vehicle id -> its view.
            max_pose_age_s: Oldest acceptable pose, s (default ``pose_timeout_s``).
            starts_enu_m: Vehicle id -> (2,) where the mission expects it (world xy, m);
                vehicles not in it are not checked.
            start_tolerance_m: Largest horizontal distance from there, m.
        """
        self._check_time(now_s)
        cfg = self._config
        max_age = cfg.pose_timeout_s if max_pose_age_s is None else max_pose_age_s
        for vehicle_id in views:
            self._check_vehicle(vehicle_id)
        problems: list[tuple[str | None, str, str]] = []  # (vehicle, category, text)
        for vehicle_id in self._ids:
            view = views.get(vehicle_id)
            if view is None:
                problems.append((vehicle_id, "telemetry", f"{vehicle_id}: no telemetry"))
                continue
            tel = view.telemetry
            link = self._link_problem(now_s, tel)
            if link is not None:
                problems.append((vehicle_id, "link", f"{vehicle_id}: link not ok: {link}"))
            start = None if starts_enu_m is None else starts_enu_m.get(vehicle_id)
            pose_problem = self._pose_problem(now_s, tel.pose, max_age, "max")
            if not tel.frame_known:
                problems.append((vehicle_id, "frame", _frame_problem(vehicle_id, tel, start)))
            elif pose_problem is not None:
                problems.append((vehicle_id, "pose", f"{vehicle_id}: {pose_problem}"))
            elif start is not None and tel.pose is not None:
                text = _start_problem(tel.pose.position_enu_m, start, start_tolerance_m)
                if text is not None:
                    problems.append((vehicle_id, "start", f"{vehicle_id}: {text}"))
            if pose_problem is None and self._fence is not None and tel.pose is not None:
                text = self._prearm_fence_problem(tel.pose.position_enu_m)
                if text is not None:
                    problems.append((vehicle_id, "fence", f"{vehicle_id}: {text}"))
            battery = _usable_fraction(tel.battery_fraction)
            if battery is not None and battery < cfg.battery_low_fraction:
                problems.append(
                    (
                        vehicle_id,
                        "battery",
                        f"{vehicle_id}: battery {battery:.1%} "
                        f"(below the low threshold {cfg.battery_low_fraction:.1%})",
                    )
                )
            latched = self._latched[vehicle_id]
            if latched is not Action.NONE:
                cause = self._cause[vehicle_id]
                why = f" ({cause.kind}: {cause.detail})" if cause is not None else ""
                problems.append(
                    (vehicle_id, "latched", f"{vehicle_id}: interlock latched {latched.name}{why}")
                )
        problems.extend(self._prearm_separation(views))

        keys = frozenset((v, category) for v, category, _ in problems)
        for problem_vehicle, category, text in problems:
            if (problem_vehicle, category) not in self._prearm_keys:
                self._emit(
                    InterlockEvent(now_s, problem_vehicle, "prearm", cfg.actions["prearm"], text)
                )
        self._prearm_keys = keys
        return [text for _, _, text in problems]

    def _prearm_fence_problem(self, position_enu_m: FloatArray) -> str | None:
        fence = self._fence
        assert fence is not None
        horizontal = fence.horizontal_distance_inside_m(position_enu_m)
        if horizontal < 0.0:
            return (
                f"{-horizontal:.2f} m outside the fence horizontally at "
                f"{_fmt_position(position_enu_m)}"
            )
        z = float(position_enu_m[2])
        if z > fence.altitude_max_m:
            return f"at {z:.2f} m, above the fence ceiling {fence.altitude_max_m:.2f} m"
        return None

    def _prearm_separation(self, views: Mapping[str, VehicleView]) -> list[tuple[None, str, str]]:
        cfg = self._config
        placed = [
            (vehicle_id, view.telemetry.pose.position_enu_m)
            for vehicle_id in self._ids
            if (view := views.get(vehicle_id)) is not None
            and view.telemetry.pose is not None
            and pose_finite(view.telemetry.pose)
        ]
        out = []
        for i, (a, pa) in enumerate(placed):
            for b, pb in placed[i + 1 :]:
                distance = float(np.linalg.norm(pa - pb))
                if distance < cfg.min_separation_m:
                    out.append(
                        (
                            None,
                            f"separation {a} {b}",
                            f"{a} and {b}: {distance:.2f} m apart "
                            f"(min {cfg.min_separation_m:.2f} m)",
                        )
                    )
        return out

    # ------------------------------------------------------------------ internals

    def _emit(self, event: InterlockEvent) -> InterlockEvent:
        self._history.append(event)
        targets = self._ids if event.vehicle_id is None else (event.vehicle_id,)
        for vehicle_id in targets:
            if event.action > self._latched[vehicle_id]:
                self._latched[vehicle_id] = event.action
                self._cause[vehicle_id] = event
        return event

    def _drop_expired_kills(self, now_s: float) -> None:
        window = self._config.kill_confirm_s
        for token, (_, requested_s) in list(self._kill_requests.items()):
            if now_s - requested_s > window:
                del self._kill_requests[token]

    def _target(self, vehicle_id: str | None) -> str:
        if vehicle_id is None:
            return f"all {len(self._ids)} vehicles"
        self._check_vehicle(vehicle_id)
        return vehicle_id

    def _check_vehicle(self, vehicle_id: str) -> None:
        if vehicle_id not in self._latched:
            raise UnknownVehicle(vehicle_id, self._ids)

    @staticmethod
    def _check_time(now_s: float) -> None:
        if (
            isinstance(now_s, bool)
            or not isinstance(now_s, int | float)
            or not math.isfinite(now_s)
        ):
            raise SafetyError(f"time must be a finite number of seconds, got {now_s!r}")


def _closest_pairs(
    ids: Sequence[str], positions: Sequence[FloatArray]
) -> list[tuple[str, float, str]]:
    """For each vehicle with at least one other: (id, distance to the closest, its id)."""
    if len(ids) < 2:
        return []
    p = np.asarray(positions, dtype=np.float64)
    distances = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    np.fill_diagonal(distances, np.inf)
    nearest = np.argmin(distances, axis=1)
    return [(ids[i], float(distances[i, j]), ids[int(j)]) for i, j in enumerate(nearest)]


__all__ = [
    "DEFAULT_ACTIONS",
    "KINDS",
    "Action",
    "ControllerHealth",
    "InterlockConfig",
    "InterlockEvent",
    "SafetySupervisor",
    "VehicleView",
    "pose_finite",
]
