"""The I/O thread of one Crazyflie: the only caller of its cflib ``Crazyflie`` object.

:class:`CrazyflieLink` runs one daemon thread that owns the ``Crazyflie``: it opens the
link, sets up the log blocks, and makes every cflib call (commander, high-level
commander, extpos, supervisor, param). cflib's own threads (its incoming-packet
handler, the UDP/radio driver, the ping thread) only run the callbacks registered here,
and each callback does nothing but put an immutable event into the thread's inbox
(which wakes it). The inbox, the cycle, the published snapshot and the answers are
those of the :class:`~bridges.iothread.IoThread` base.

Each cycle the thread applies every event and request in its inbox, runs the command in
progress (send, resend, verify against the supervisor bitfield from the log, deadline),
sends what is due (the streamed setpoint at ``setpoint_rate_hz``, the latest external
pose at ``extpos_rate_hz``, the emergency-stop watchdog at
:data:`ESTOP_WATCHDOG_PERIOD_S`), finishes a landing (high-level stop and disarm once on
the ground), then publishes one immutable :class:`CrazyflieSnapshot` by a single
reference swap and notifies waiters.

Log blocks: ``stateEstimate.{x,y,z,vx,vy,vz}`` (24 bytes) every ``state_period_ms`` and
``supervisor.info``, ``pm.vbat``, ``pm.batteryLevel``, ``stateEstimate.yaw`` (11 bytes)
every ``status_period_ms``. A Crazyflie log packet holds at most 26 bytes of data.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridges.base import (
    BridgeError,
    CommandRejected,
    CommandTimeout,
    FlightMode,
    LinkLost,
    Pose,
    Setpoint,
    Telemetry,
)
from bridges.crazyflie import codec
from bridges.crazyflie.codec import SupervisorState
from bridges.iothread import (
    MAX_IDLE_S,
    ActiveCommand,
    Answered,
    CommandQueue,
    ForwardPose,
    IoThread,
    SetpointStream,
    StopStream,
    StreamSetpoint,
    next_on_grid,
)

_log = logging.getLogger(__name__)

ESTOP_WATCHDOG_PERIOD_S = 0.25
"""Period of the supervisor's emergency-stop watchdog packet (the firmware stops the
motors 1 s after the last one)."""
HOLD_DURATION_S = 1.0
"""Duration of the high-level go-to that brakes into a hover (HOLD, stop_setpoints)."""
LANDED_HEIGHT_M = 0.1
"""Height above the take-off ground below which a landing vehicle counts as down."""
DISARM_RETRY_S = 0.5
MAX_DISARM_SENDS = 6
YAW_GAIN_PER_S = 2.0


@dataclass(frozen=True, slots=True)
class CrazyflieStats:
    """Counters and link internals of a :class:`~bridges.crazyflie.CrazyflieBridge`.

    Attributes:
        phase: ``"connecting"`` (TOCs and parameters downloading), ``"setup"`` (log
            blocks requested, not both delivered yet), ``"connected"``, ``"failed"`` (could not
            connect), ``"lost"`` (cflib reported the link lost) or ``"closed"``.
        error: Why the link failed or was lost (cflib's message), or None.
        state_packets: State log packets received.
        status_packets: Status log packets received.
        rejected_states: State packets with non-finite values (dropped).
        setpoints_ignored_mode: Setpoints handed to the bridge outside GUIDED (not sent).
        setpoint_errors: Setpoints that could not be encoded (never sent).
        extpos_sent: External positions sent to the estimator.
        extpos_superseded: Poses replaced by a newer one before their send slot.
        estop_watchdogs_sent: Emergency-stop watchdog packets sent.
        notify_stops_sent: Notify-setpoint-stop packets sent (stream -> high level).
        hl_commands_sent: High-level commander packets sent.
        commands_retried: Command resends without confirmation.
        cflib_errors: Exceptions raised by cflib calls in the I/O thread.
        latency_ms: cflib's 95th-percentile round-trip latency (its 10 Hz ping), or None.
        link_quality_percent: Radio link quality (retries; radio links only), or None.
        supervisor_bits: Latest ``supervisor.info``, or None.
        estimate_cf_m: Latest position estimate in the Crazyflie frame, or None.
        streaming_since_s: Station time the current setpoint stream began, or None.
        time_s: Station time of this snapshot.
    """

    phase: str = "connecting"
    error: str | None = None
    state_packets: int = 0
    status_packets: int = 0
    rejected_states: int = 0
    setpoints_ignored_mode: int = 0
    setpoint_errors: int = 0
    extpos_sent: int = 0
    extpos_superseded: int = 0
    estop_watchdogs_sent: int = 0
    notify_stops_sent: int = 0
    hl_commands_sent: int = 0
    commands_retried: int = 0
    cflib_errors: int = 0
    latency_ms: float | None = None
    link_quality_percent: float | None = None
    supervisor_bits: int | None = None
    estimate_cf_m: tuple[float, float, float] | None = None
    streaming_since_s: float | None = None
    time_s: float = 0.0


_COUNTERS = (
    "state_packets",
    "status_packets",
    "rejected_states",
    "setpoints_ignored_mode",
    "setpoint_errors",
    "extpos_sent",
    "extpos_superseded",
    "estop_watchdogs_sent",
    "notify_stops_sent",
    "hl_commands_sent",
    "commands_retried",
    "cflib_errors",
)


@dataclass(frozen=True, slots=True)
class CrazyflieSnapshot:
    """What the I/O thread publishes each cycle (swapped as one reference).

    Attributes:
        telemetry: The telemetry (``link_ok`` is computed by the reader).
        stats: Counters and internals.
        alive: Whether the I/O thread runs.
        last_rx_s: Station time of the last packet of the vehicle (log data or a ping
            answer), or None.
        status_time_s: Station time of the last status packet, or None.
    """

    telemetry: Telemetry
    stats: CrazyflieStats
    alive: bool
    last_rx_s: float | None
    status_time_s: float | None


# ---- requests posted by the bridge --------------------------------------------------


@dataclass(frozen=True, slots=True)
class CommandRequest(Answered[None]):
    """One command, answered through ``result`` (None, or a :class:`BridgeError`) by
    ``deadline_s``.

    Attributes:
        action: ``"arm"``, ``"disarm"``, ``"takeoff"``, ``"guided"``, ``"hold"``,
            ``"land"`` or ``"kill"``.
        height_m: Takeoff height above the current ground (``"takeoff"`` only).
    """

    action: str
    height_m: float = 0.0


# ---- events posted by cflib's callbacks ------------------------------------------------


@dataclass(frozen=True, slots=True)
class _LinkEvent:
    kind: str  # "connected", "fully_connected", "failed", "lost"
    message: str
    time_s: float


@dataclass(frozen=True, slots=True)
class _LogData:
    block: str  # "state" or "status"
    values: Mapping[str, float]
    time_s: float


@dataclass(frozen=True, slots=True)
class _LogFailed:
    block: str
    message: str


@dataclass(frozen=True, slots=True)
class _Statistic:
    kind: str  # "latency" or "quality"
    value: float
    time_s: float


_Item = (
    CommandRequest
    | StreamSetpoint
    | StopStream
    | ForwardPose
    | _LinkEvent
    | _LogData
    | _LogFailed
    | _Statistic
)

_MODE_NAMES = {
    FlightMode.GUIDED: "GUIDED",
    FlightMode.HOLD: "HOLD",
    FlightMode.LAND: "LAND",
    FlightMode.OTHER: "IDLE",
}


_Active = ActiveCommand[CommandRequest]


class CrazyflieLink(IoThread[CrazyflieSnapshot, _Item]):
    """The I/O thread of one Crazyflie; created and driven by ``CrazyflieBridge``.

    Args:
        vehicle_id: The mission's name of the vehicle.
        uri: cflib link URI.
        crazyflie_factory: Builds the cflib ``Crazyflie`` (called on the I/O thread).
        clock: Station monotonic clock (s).
        setpoint_rate_hz: Re-send rate of the streamed setpoint.
        extpos_rate_hz: Highest rate at which external poses are forwarded.
        send_orientation: Forward the yaw with the position (``send_extpose``).
        estop_watchdog: Send the supervisor's emergency-stop watchdog from the first
            arming request on.
        frame_offset_m: The Crazyflie's origin in the station's world frame.
        state_period_ms: Period of the state log block (10..2540 ms).
        status_period_ms: Period of the status log block (10..2540 ms).
        command_timeout_s: Resend a command not confirmed after this long.
        command_retries: Resends of an unconfirmed command.
        takeoff_speed_mps: Mean climb speed of a takeoff (sets its duration).
        land_speed_mps: Mean descent speed of a landing.
        max_yaw_rate_dps: Clamp of yaw-rate commands.
        params: Parameters to set once connected (complete name -> value).
    """

    def __init__(
        self,
        vehicle_id: str,
        uri: str,
        *,
        crazyflie_factory: Callable[[], Any],
        clock: Callable[[], float],
        setpoint_rate_hz: float,
        extpos_rate_hz: float,
        send_orientation: bool,
        estop_watchdog: bool,
        frame_offset_m: np.ndarray,
        state_period_ms: int,
        status_period_ms: int,
        command_timeout_s: float,
        command_retries: int,
        takeoff_speed_mps: float,
        land_speed_mps: float,
        max_yaw_rate_dps: float,
        params: Mapping[str, float],
    ) -> None:
        super().__init__(vehicle_id, thread_name=f"crazyflie-{vehicle_id}", clock=clock)
        self.uri = uri
        self._factory = crazyflie_factory
        self._extpos_period_s = 1.0 / extpos_rate_hz
        self._send_orientation = send_orientation
        self._estop_watchdog = estop_watchdog
        self._offset = frame_offset_m
        self._state_period_ms = state_period_ms
        self._status_period_ms = status_period_ms
        self._command_timeout_s = command_timeout_s
        self._command_retries = command_retries
        self._takeoff_speed = takeoff_speed_mps
        self._land_speed = land_speed_mps
        self._max_yaw_rate = max_yaw_rate_dps
        self._params = dict(params)
        self.failure_cause: BaseException | None = None
        """The cflib exception that made the link fail (set before the failure is
        published), or None."""

        # ---- everything below is owned by the I/O thread --------------------------
        self._cf: Any = None
        self._phase = "connecting"
        self._error: str | None = None
        self._counts = dict.fromkeys(_COUNTERS, 0)
        self._pose: Pose | None = None
        self._estimate_cf: np.ndarray | None = None
        self._estimate_v: np.ndarray | None = None
        self._estimate_time_s: float | None = None
        self._yaw_rad: float | None = None
        self._status: SupervisorState | None = None
        self._status_time_s: float | None = None
        self._battery_v: float | None = None
        self._battery_fraction: float | None = None
        self._last_rx_s: float | None = None
        self._latency_ms: float | None = None
        self._quality: float | None = None
        self._mode = FlightMode.OTHER
        self._stream: SetpointStream[Setpoint] = SetpointStream(1.0 / setpoint_rate_hz)
        self._pending_pose: Pose | None = None
        self._next_extpos_s = -math.inf
        self._estop_on = False
        self._next_estop_s = math.inf
        self._ground_z_cf = 0.0
        self._disarm_sends = 0
        self._next_disarm_s = -math.inf
        self._warned: set[str] = set()
        self._commands: CommandQueue[CommandRequest, _Active] = CommandQueue(_Active, self._answer)
        self.snapshot = self._build_snapshot(clock(), alive=True)

    # ---- cflib callbacks (cflib's threads): post and return --------------------------

    def _post_link(self, kind: str, message: str = "") -> None:
        self._put(_LinkEvent(kind, message, self._clock()))

    def _post_log(self, block: str, data: Mapping[str, float]) -> None:
        self._put(_LogData(block, dict(data), self._clock()))

    # ---- the I/O thread -------------------------------------------------------------

    def _open(self) -> None:
        try:
            cf = self._factory()
            cf.connected.add_callback(lambda uri: self._post_link("connected"))
            cf.fully_connected.add_callback(lambda uri: self._post_link("fully_connected"))
            cf.connection_failed.add_callback(lambda uri, msg: self._post_link("failed", msg))
            cf.connection_lost.add_callback(lambda uri, msg: self._post_link("lost", msg))
            stats = cf.link_statistics
            stats.latency_updated.add_callback(
                lambda ms: self._put(_Statistic("latency", float(ms), self._clock()))
            )
            stats.link_quality_updated.add_callback(
                lambda pct: self._put(_Statistic("quality", float(pct), self._clock()))
            )
            self._cf = cf
            cf.open_link(self.uri)
        except Exception as e:  # cflib raises bare Exceptions; the bridge reports them
            self._counts["cflib_errors"] += 1
            self.failure_cause = e
            self._phase = "failed"
            self._error = f"cannot open {self.uri}: {e!r}"

    def _close(self) -> None:
        cf, self._cf = self._cf, None
        if cf is not None:
            try:
                # cflib sends a zero-thrust setpoint first: the motors stop.
                cf.close_link()
            except Exception as e:  # closing must not fail the shutdown
                _log.warning("%s: close_link: %r", self.vehicle_id, e)
        if self._phase not in ("failed", "lost"):
            self._phase = "closed"

    def _service(self, now: float) -> None:
        self._service_command(now)
        self._service_setpoint(now)
        self._service_extpos(now)
        self._service_estop(now)
        self._service_landing(now)

    def _fail_work(self, error: BridgeError) -> None:
        self._commands.fail(error)

    def _next_wakeup(self, now: float) -> float:
        wake = min(self._stream.next_s, self._next_estop_s, now + MAX_IDLE_S)
        if self._pending_pose is not None:
            wake = min(wake, self._next_extpos_s)
        return wake

    def _apply(self, item: _Item, now: float) -> None:
        if isinstance(item, _LogData):
            self._on_log(item)
        elif isinstance(item, _Statistic):
            self._last_rx_s = item.time_s
            if item.kind == "latency":
                self._latency_ms = item.value
            else:
                self._quality = item.value
        elif isinstance(item, StreamSetpoint):
            self._start_or_update_stream(item.setpoint, now)
        elif isinstance(item, StopStream):
            self._stop_stream(hold=True)
        elif isinstance(item, ForwardPose):
            if self._pending_pose is not None:
                self._counts["extpos_superseded"] += 1
            self._pending_pose = item.pose
        elif isinstance(item, CommandRequest):
            self._commands.submit(item)
        elif isinstance(item, _LinkEvent):
            self._on_link_event(item)
        elif isinstance(item, _LogFailed):
            self._error = f"log block {item.block}: {item.message}"
            self._counts["cflib_errors"] += 1

    # ---- link events ---------------------------------------------------------------

    def _on_link_event(self, event: _LinkEvent) -> None:
        if event.kind == "fully_connected" and self._phase == "connecting":
            self._setup()
        elif event.kind == "failed":
            self._phase = "failed"
            self._error = event.message or "connection failed"
            self._commands.fail(LinkLost(self.vehicle_id, f"connection failed: {self._error}"))
        elif event.kind == "lost":
            self._phase = "lost"
            self._error = event.message or "connection lost"
            self._stream.stop()
            self._commands.fail(LinkLost(self.vehicle_id, f"link lost: {self._error}"))

    def _setup(self) -> None:
        """Once TOCs and parameters are in: parameters, then the two log blocks."""
        from cflib.crazyflie.log import LogConfig  # cflib is imported lazily: a test

        # may inject a fake Crazyflie without it being needed anywhere else.
        cf = self._cf
        try:
            wanted = dict(self._params)
            if "commander.enHighLevel" not in wanted and self._has_param("commander.enHighLevel"):
                wanted["commander.enHighLevel"] = 1.0
            for name, value in wanted.items():
                cf.param.set_value(name, value)
            state = LogConfig(name="station-state", period_in_ms=self._state_period_ms)
            for name in codec.STATE_VARIABLES:
                state.add_variable(name, "float")
            status = LogConfig(name="station-status", period_in_ms=self._status_period_ms)
            status.add_variable("supervisor.info", "uint16_t")
            status.add_variable("pm.vbat", "float")
            status.add_variable("pm.batteryLevel", "uint8_t")
            status.add_variable("stateEstimate.yaw", "float")
            for block, config in (("state", state), ("status", status)):
                config.data_received_cb.add_callback(
                    lambda ts, data, conf, block=block: self._post_log(block, data)
                )
                config.error_cb.add_callback(
                    lambda conf, msg, block=block: self._put(_LogFailed(block, str(msg)))
                )
                cf.log.add_config(config)
                config.start()
        except Exception as e:  # KeyError/AttributeError/Exception from cflib
            self._counts["cflib_errors"] += 1
            self.failure_cause = e
            self._phase = "failed"
            self._error = f"setup failed: {e!r}"
            return
        self._phase = "setup"

    def _has_param(self, name: str) -> bool:
        try:
            return self._cf.param.toc.get_element_by_complete_name(name) is not None
        except Exception:  # a fake or an old cflib without a TOC: assume absent
            return False

    def _on_log(self, item: _LogData) -> None:
        self._last_rx_s = item.time_s
        self._apply_log(item)
        if self._phase == "setup" and self._status is not None and self._pose is not None:
            self._phase = "connected"  # both blocks flow: telemetry is complete

    def _apply_log(self, item: _LogData) -> None:
        values = item.values
        if item.block == "state":
            self._counts["state_packets"] += 1
            yaw_deg = None if self._yaw_rad is None else math.degrees(self._yaw_rad)
            pose = codec.pose_from_state(
                values, yaw_deg=yaw_deg, offset_m=self._offset, time_s=item.time_s
            )
            if pose is None:
                self._counts["rejected_states"] += 1
                return
            self._pose = pose
            self._estimate_cf = codec.cf_from_world(pose.position_enu_m, self._offset)
            self._estimate_v = np.array(pose.velocity_enu_mps)
            self._estimate_time_s = item.time_s
            return
        self._counts["status_packets"] += 1
        self._status_time_s = item.time_s
        bits = values.get("supervisor.info")
        if bits is not None:
            self._status = SupervisorState(int(bits))
        vbat = values.get("pm.vbat")
        if vbat is not None and math.isfinite(vbat):
            self._battery_v = float(vbat)
        self._battery_fraction = codec.battery_fraction(values.get("pm.batteryLevel"))
        yaw = values.get("stateEstimate.yaw")
        if yaw is not None and math.isfinite(yaw):
            self._yaw_rad = codec.wrap_angle(math.radians(yaw))

    # ---- cflib calls -------------------------------------------------------------------

    def _call(self, what: str, fn: Callable[[], object]) -> BridgeError | None:
        """Run one cflib call; its exception comes back as a BridgeError (never raised)."""
        try:
            fn()
        except Exception as e:  # cflib raises bare Exception, ValueError, struct.error...
            self._counts["cflib_errors"] += 1
            # Counted always; logged as a warning the first time per call, then quietly
            # (a failing 20 Hz stream must not flood the log).
            level = logging.DEBUG if what in self._warned else logging.WARNING
            self._warned.add(what)
            _log.log(level, "%s: %s failed: %r", self.vehicle_id, what, e)
            error = BridgeError(self.vehicle_id, f"{what}: {e!r}")
            error.__cause__ = e
            return error
        return None

    def _notify_stop(self) -> None:
        if (
            self._call(
                "notify setpoint stop", lambda: self._cf.commander.send_notify_setpoint_stop()
            )
            is None
        ):
            self._counts["notify_stops_sent"] += 1

    def _hl(self, what: str, fn: Callable[[Any], object]) -> BridgeError | None:
        error = self._call(what, lambda: fn(self._cf.high_level_commander))
        if error is None:
            self._counts["hl_commands_sent"] += 1
        return error

    def _hold_here(self) -> BridgeError | None:
        """Hand over to the high-level commander: brake into a hover where it is."""
        if self._estimate_cf is None:
            return BridgeError(self.vehicle_id, "hold: no position estimate yet")
        v = self._estimate_v if self._estimate_v is not None else np.zeros(3)
        # Aim half a braking time ahead: the go-to decelerates smoothly over its duration.
        target = self._estimate_cf + 0.5 * HOLD_DURATION_S * v
        yaw = self._yaw_rad or 0.0
        return self._hl(
            "high-level go_to (hold)",
            lambda hl: hl.go_to(
                float(target[0]), float(target[1]), float(target[2]), yaw, HOLD_DURATION_S
            ),
        )

    # ---- streaming -------------------------------------------------------------------

    def _start_or_update_stream(self, setpoint: Setpoint, now: float) -> None:
        if self._mode is not FlightMode.GUIDED or self._phase not in ("setup", "connected"):
            self._counts["setpoints_ignored_mode"] += 1
            return
        self._stream.update(setpoint, now)

    def _stop_stream(self, *, hold: bool) -> None:
        was_streaming = self._stream.stop()
        if not was_streaming or self._cf is None:
            return
        self._notify_stop()
        if hold and self._status is not None and self._status.flying:
            self._hold_here()

    def _service_setpoint(self, now: float) -> None:
        setpoint = self._stream.due(now)
        if setpoint is None:
            return
        age = 0.0 if self._estimate_time_s is None else now - self._estimate_time_s
        try:
            wire = codec.setpoint_to_wire(
                setpoint,
                estimate_cf_m=self._estimate_cf,
                estimate_velocity_mps=self._estimate_v,
                estimate_age_s=age,
                yaw_rad=self._yaw_rad,
                yaw_gain_per_s=YAW_GAIN_PER_S,
                max_yaw_rate_dps=self._max_yaw_rate,
            )
        except ValueError as e:
            self._counts["setpoint_errors"] += 1
            _log.error("%s: setpoint not sent: %s", self.vehicle_id, e)
            wire = None
        error: BridgeError | None = None
        if wire is not None:
            commander = self._cf.commander
            if isinstance(wire, codec.VelocityWorldCommand):
                error = self._call(
                    "velocity setpoint",
                    lambda: commander.send_velocity_world_setpoint(
                        wire.vx_mps, wire.vy_mps, wire.vz_mps, wire.yaw_rate_dps
                    ),
                )
            else:
                error = self._call(
                    "full-state setpoint",
                    lambda: commander.send_full_state_setpoint(
                        list(wire.position_m),
                        list(wire.velocity_mps),
                        list(wire.accel_mps2),
                        list(wire.orientation_xyzw),
                        0.0,
                        0.0,
                        0.0,
                    ),
                )
        self._stream.advance(now, sent=wire is not None and error is None)  # on the grid

    def _service_extpos(self, now: float) -> None:
        pose = self._pending_pose
        if pose is None or now < self._next_extpos_s or self._phase not in ("setup", "connected"):
            return
        self._pending_pose = None
        p = codec.cf_from_world(pose.position_enu_m, self._offset)
        x, y, z = float(p[0]), float(p[1]), float(p[2])
        extpos = self._cf.extpos
        if self._send_orientation and pose.yaw_enu_rad is not None:
            qx, qy, qz, qw = codec.yaw_quaternion_xyzw(pose.yaw_enu_rad)
            error = self._call("send_extpose", lambda: extpos.send_extpose(x, y, z, qx, qy, qz, qw))
        else:
            error = self._call("send_extpos", lambda: extpos.send_extpos(x, y, z))
        if error is None:
            self._counts["extpos_sent"] += 1
        # a steady grid: no bursts
        self._next_extpos_s = next_on_grid(self._next_extpos_s, self._extpos_period_s, now)

    def _service_estop(self, now: float) -> None:
        if not self._estop_on or now < self._next_estop_s or self._phase != "connected":
            return
        if (
            self._call(
                "emergency-stop watchdog",
                lambda: self._cf.supervisor.send_emergency_stop_watchdog(),
            )
            is None
        ):
            self._counts["estop_watchdogs_sent"] += 1
        self._next_estop_s = now + ESTOP_WATCHDOG_PERIOD_S

    def _service_landing(self, now: float) -> None:
        """In LAND, once down: stop the high-level commander and disarm (repeatedly)."""
        status = self._status
        if self._mode is not FlightMode.LAND or status is None or self._estimate_cf is None:
            return
        if status.flying or self._estimate_cf[2] - self._ground_z_cf > LANDED_HEIGHT_M:
            self._disarm_sends = 0
            return
        if not status.armed or self._disarm_sends >= MAX_DISARM_SENDS:
            return
        if now < self._next_disarm_s:
            return
        if self._disarm_sends == 0:
            self._hl("high-level stop", lambda hl: hl.stop())
        self._call("disarm", lambda: self._cf.supervisor.send_arming_request(False))
        self._disarm_sends += 1
        self._next_disarm_s = now + DISARM_RETRY_S

    # ---- commands -------------------------------------------------------------------

    def _service_command(self, now: float) -> None:
        active = self._commands.current()
        if active is None:
            return
        request = active.request
        if self._phase in ("failed", "lost", "closed"):
            self._commands.finish(
                active, LinkLost(self.vehicle_id, f"{request.action}: link is down")
            )
            return
        if active.sends == 0:
            error = self._precheck(request)
            if error is not None:
                self._commands.finish(active, error if isinstance(error, BridgeError) else None)
                return
        else:
            outcome = self._verify(active, now)
            if outcome is not False:
                self._commands.finish(active, outcome if isinstance(outcome, BridgeError) else None)
                return
        if now >= request.deadline_s:
            self._commands.finish(
                active,
                CommandTimeout(
                    self.vehicle_id,
                    f"{request.action}: not confirmed after {active.sends} send(s) "
                    f"(supervisor: {self._describe_status()})",
                ),
            )
            return
        if active.sends > 0 and now - active.sent_at < self._command_timeout_s:
            return
        if active.sends > self._command_retries:
            return  # no more resends: wait for confirmation until the deadline
        if active.sends > 0:
            self._counts["commands_retried"] += 1
        error = self._send_command(request)
        if error is not None:
            self._commands.finish(active, error)
            return
        active.sends += 1
        active.sent_at = now

    def _describe_status(self) -> str:
        return "unknown" if self._status is None else self._status.describe()

    def _precheck(self, request: CommandRequest) -> BridgeError | bool | None:
        """Before the first send: an error, True (done without sending) or None (send)."""
        status = self._status
        vid, action = self.vehicle_id, request.action
        if self._phase != "connected" or status is None:
            return BridgeError(vid, f"{action}: not connected (no supervisor state yet)")
        if action == "kill":
            self._stop_stream(hold=False)
            return None
        if status.locked:
            return CommandRejected(vid, f"{action}: emergency-stopped (locked): reboot it")
        if action == "guided":
            if status.crashed:
                return CommandRejected(vid, "guided: crashed (needs crash recovery)")
            self._mode = FlightMode.GUIDED
            return True
        if action == "arm":
            if not status.armed and not status.can_be_armed:
                return CommandRejected(vid, f"arm: cannot be armed ({status.describe()})")
            if self._estop_watchdog and not self._estop_on:
                self._estop_on = True  # from now on, until the link closes
                self._next_estop_s = self._clock()
            return True if status.armed else None
        if action == "disarm":
            return True if not status.armed else None
        if action == "takeoff":
            if not status.armed:
                return CommandRejected(vid, "takeoff: not armed")
            if status.flying:
                return CommandRejected(vid, "takeoff: already flying")
            if self._estimate_cf is None:
                return CommandRejected(vid, "takeoff: no position estimate")
            self._stop_stream(hold=False)
            self._ground_z_cf = float(self._estimate_cf[2])
            return None
        if action == "hold":
            self._stop_stream(hold=False)
            self._mode = FlightMode.HOLD
            return True if not status.flying else None
        if action == "land":
            self._stop_stream(hold=False)
            self._mode = FlightMode.LAND
            self._disarm_sends = 0
            return True if not status.flying else None
        return BridgeError(vid, f"unknown command {action!r}")

    def _send_command(self, request: CommandRequest) -> BridgeError | None:
        action = request.action
        supervisor = self._cf.supervisor
        if action == "arm":
            return self._call("arming request", lambda: supervisor.send_arming_request(True))
        if action == "disarm":
            return self._call("disarming request", lambda: supervisor.send_arming_request(False))
        if action == "kill":
            return self._call("emergency stop", lambda: supervisor.send_emergency_stop())
        if action == "takeoff":
            target = self._ground_z_cf + request.height_m
            duration = max(1.0, request.height_m / self._takeoff_speed)
            return self._hl("high-level takeoff", lambda hl: hl.takeoff(target, duration, yaw=None))
        if action == "hold":
            return self._hold_here()
        if action == "land":
            if self._estimate_cf is None:
                return BridgeError(self.vehicle_id, "land: no position estimate")
            height = max(0.0, float(self._estimate_cf[2]) - self._ground_z_cf)
            duration = max(1.0, height / self._land_speed)
            ground = self._ground_z_cf
            return self._hl("high-level land", lambda hl: hl.land(ground, duration, yaw=None))
        return BridgeError(self.vehicle_id, f"unknown command {action!r}")

    def _verify(self, active: _Active, now: float) -> BridgeError | bool:
        """After a send: an error, True (confirmed) or False (not yet)."""
        status = self._status
        status_time = self._status_time_s
        if status is None or status_time is None or status_time <= active.sent_at:
            return False  # no supervisor state built after the send yet
        action = active.request.action
        settled = status_time - active.sent_at >= 2.5e-3 * self._status_period_ms
        if action == "arm":
            if status.armed:
                return True
            if settled and not status.can_be_armed:
                return CommandRejected(
                    self.vehicle_id, f"arm refused: cannot be armed ({status.describe()})"
                )
            return False
        if action == "disarm":
            return not status.armed
        if action == "kill":
            return status.locked or not status.armed
        if action in ("takeoff", "hold", "land"):
            if status.hl_active:
                return True
            if settled and not status.armed:
                return CommandRejected(self.vehicle_id, f"{action}: the vehicle disarmed")
            return False
        return BridgeError(self.vehicle_id, f"unknown command {action!r}")

    # ---- publishing ------------------------------------------------------------------

    def _mode_name(self) -> str:
        status = self._status
        base = _MODE_NAMES[self._mode]
        if status is None:
            return base
        if status.locked:
            return "LOCKED"
        if status.crashed:
            return "CRASHED"
        if self._stream.since_s is not None:
            return f"{base} (stream)"
        if status.hl_active:
            return f"{base} (high-level)"
        return base

    def _build_snapshot(self, now: float, *, alive: bool) -> CrazyflieSnapshot:
        status = self._status
        pose = self._pose
        ready = bool(
            status is not None
            and (status.can_be_armed or status.armed)
            and not status.locked
            and not status.crashed
        )
        telemetry = Telemetry(
            vehicle_id=self.vehicle_id,
            pose=pose,
            mode=self._mode,
            mode_name=self._mode_name(),
            armed=bool(status is not None and status.armed),
            landed=True if status is None else not status.flying,
            ready=ready,
            battery_fraction=self._battery_fraction,
            battery_voltage_v=self._battery_v,
            last_heartbeat_s=self._last_rx_s,
            link_ok=False,  # computed by the reader from the age of the last packet
            setpoints_sent=self._stream.sent,
            max_setpoint_gap_s=self._stream.max_gap_s,
            time_s=now,
        )
        estimate = self._estimate_cf
        stats = CrazyflieStats(
            phase=self._phase,
            error=self._error,
            **self._counts,
            latency_ms=self._latency_ms,
            link_quality_percent=self._quality,
            supervisor_bits=None if status is None else status.bits,
            estimate_cf_m=None
            if estimate is None
            else (float(estimate[0]), float(estimate[1]), float(estimate[2])),
            streaming_since_s=self._stream.since_s,
            time_s=now,
        )
        return CrazyflieSnapshot(telemetry, stats, alive, self._last_rx_s, self._status_time_s)


__all__ = [
    "ESTOP_WATCHDOG_PERIOD_S",
    "CommandRequest",
    "CrazyflieLink",
    "CrazyflieSnapshot",
    "CrazyflieStats",
]
