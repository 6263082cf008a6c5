"""The I/O thread of one MAVLink vehicle: the only owner of its socket and parser.

:class:`MavlinkLink` is an :class:`~bridges.iothread.IoThread` (the inbox, the cycle,
the published snapshot and the answers are the base's). Each cycle it applies every
request posted to its inbox, drains the socket (at most ``MAX_DATAGRAMS_PER_CYCLE``
reads, so that a flood cannot starve the sends), sends the GCS heartbeat (1 Hz), the
streamed setpoint (``setpoint_rate_hz``) and the command in progress (with its
retries), then publishes one immutable :class:`LinkSnapshot`; the socket's readability
wakes it. Nothing else in the process touches the connection; every send still goes
through one lock because pymavlink's ``send`` has none.

Commands run one at a time (a COMMAND_ACK names the command but not its parameters, so
two commands of the same id in flight could not be told apart). A command is resent
with ``confirmation`` incremented every ``command_timeout_s`` until acknowledged, up to
``command_retries`` resends and never past its deadline; an accepted command may then
have to be *confirmed* by the heartbeat (a mode shown stably, the armed flag).
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridges.base import (
    BridgeError,
    CommandRejected,
    CommandTimeout,
    FlightMode,
    FloatArray,
    Pose,
    Setpoint,
    Telemetry,
)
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
from bridges.mavlink import codec, params
from bridges.mavlink.modes import (
    PX4_MAIN_AUTO,
    PX4_SUB_TAKEOFF,
    Autopilot,
    ModeRequest,
    decode_mode,
    px4_split,
)
from groundstation.geodesy import FrameTransform, GeodeticPoint, geodetic_to_enu

_log = logging.getLogger(__name__)

MAX_DATAGRAMS_PER_CYCLE = 256
UDP_RECEIVE_BUFFER_BYTES = 1 << 20
HEARTBEAT_PERIOD_S = 1.0
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
    7: "COMMAND_LONG_ONLY",
    8: "COMMAND_INT_ONLY",
    9: "UNSUPPORTED_MAV_FRAME",
}
# A heartbeat that shows the old mode this soon after the ACK may have been built
# before the autopilot switched (PX4 builds heartbeats in another task than the one
# that acknowledges); later than this it means the mode was reverted.
MODE_ACK_GRACE_S = 0.3
# MAVLink 2 signing timestamps count 10 µs units since 2015-01-01 00:00:00 UTC.
_SIGNING_EPOCH_UNIX_S = 1420070400
MAV_CMD_REQUEST_MESSAGE = 512
MSG_GPS_GLOBAL_ORIGIN = 49
MSG_HOME_POSITION = 242
ORIGIN_REQUEST_PERIOD_S = 1.0
"""GPS_GLOBAL_ORIGIN / HOME_POSITION are asked for this often while unknown (neither
autopilot streams them: both send them once when they change, and on request)."""
ORIGIN_REFRESH_PERIOD_S = 5.0
"""A known EKF origin is asked for again this often: PX4 moves its frame to any
SET_GPS_GLOBAL_ORIGIN it gets, from whoever sends it."""
ORIGIN_SHARE_PERIOD_S = 2.0
"""SET_GPS_GLOBAL_ORIGIN is resent this often while the vehicle has no origin: ArduCopter
ignores it until its EKF has initialised (measured: ~4.4 s after boot)."""
ORIGIN_SETTLE_S = 1.0
"""After a SET_GPS_GLOBAL_ORIGIN the frame counts as known only from an origin reported
this long after it: one that crossed it on the wire may be the old one."""
HOME_MISMATCH_TOLERANCE_M = 1.0
"""HOME_POSITION's place and local position may disagree by this much (measured: 0.1 m)
before the learnt EKF origin counts as stale."""
PARAM_READS_IN_FLIGHT = 8
"""PARAM_REQUEST_READs outstanding at once (ArduPilot queues about 20 requests a link)."""


@dataclass(frozen=True, slots=True)
class MavlinkStats:
    """Counters and link internals of a :class:`~bridges.mavlink.MavlinkBridge`.

    Attributes:
        messages_received: Messages parsed from the target autopilot.
        heartbeats_received: HEARTBEATs among them.
        foreign_messages: Well-formed messages from other systems/components (ignored).
        rejected_messages: Messages from the target with non-finite fields (dropped).
        parse_errors: Byte runs or datagrams that failed to parse (bad CRC, junk, ...).
        unknown_messages: Frames with a message id outside the dialect (unchecked, dropped).
        signature_errors: Messages dropped for a missing or wrong MAVLink 2 signature.
        io_errors: Socket errors survived by the I/O thread.
        heartbeats_sent: GCS heartbeats sent.
        commands_sent: COMMAND_LONG messages sent (retries included).
        commands_retried: COMMAND_LONG resends after an ACK timeout.
        ekf_flags: Latest EKF_STATUS_REPORT / ESTIMATOR_STATUS flags, or None.
        streaming_since_s: Station time the current setpoint stream began, or None.
        home_altitude_amsl_m: Altitude (AMSL, m) of the vehicle's home: GLOBAL_POSITION_INT
            ``alt - relative_alt`` (both autopilots give ``relative_alt`` above home),
            or None if unknown.
        time_s: Station time of this snapshot.
        signed_messages: Messages from the target whose signature verified with the key.
        wrongly_signed: Signed messages whose signature did not verify with the key
            (dropped, or let through while a key is being installed).
    """

    messages_received: int = 0
    heartbeats_received: int = 0
    foreign_messages: int = 0
    rejected_messages: int = 0
    parse_errors: int = 0
    unknown_messages: int = 0
    signature_errors: int = 0
    io_errors: int = 0
    heartbeats_sent: int = 0
    commands_sent: int = 0
    commands_retried: int = 0
    ekf_flags: int | None = None
    streaming_since_s: float | None = None
    home_altitude_amsl_m: float | None = None
    time_s: float = 0.0
    signed_messages: int = 0
    wrongly_signed: int = 0
    home_altitude_time_s: float | None = None
    """Station time of the GLOBAL_POSITION_INT ``home_altitude_amsl_m`` comes from."""
    armed_since_s: float | None = None
    """Station time of the first heartbeat of the current armed period (None: disarmed).
    PX4 sets its home again when it arms: a home altitude older than this is stale."""
    poses_withheld: int = 0
    """LOCAL_POSITION_NEDs not turned into poses because the frame was not known."""
    origin_requests: int = 0
    """REQUEST_MESSAGEs sent for GPS_GLOBAL_ORIGIN and HOME_POSITION."""
    origins_shared: int = 0
    """SET_GPS_GLOBAL_ORIGINs sent to give the vehicle the world origin."""
    frame_mismatches: int = 0
    """Times HOME_POSITION showed the learnt EKF origin stale (it was dropped, asked again)."""
    home_mismatch_m: float | None = None
    """Distance between HOME_POSITION's place and its local position in the world (m)."""


@dataclass(frozen=True, slots=True)
class LinkSnapshot:
    """What the I/O thread publishes each cycle (swapped as one reference)."""

    telemetry: Telemetry
    stats: MavlinkStats
    alive: bool


# ---- requests posted to the I/O thread -------------------------------------------


@dataclass(frozen=True, slots=True)
class VerifyMode:
    """Confirm a mode change: every heartbeat from the ACK on shows ``request``, the last
    one at least ``settle_s`` after the ACK."""

    request: ModeRequest
    settle_s: float


@dataclass(frozen=True, slots=True)
class VerifyArmed:
    """Confirm an (un)arming: a heartbeat after the ACK shows ``armed``."""

    armed: bool


@dataclass(frozen=True, slots=True)
class CommandRequest(Answered[None]):
    """One COMMAND_LONG to run, answered through ``result`` (None, or a
    :class:`BridgeError`) by ``deadline_s``.

    Attributes:
        label: Human name for errors (``"set mode GUIDED"``).
        command: MAV_CMD id.
        params: param1 … param7.
        verify: A heartbeat condition that must follow the ACK, or None.
        unsigned: Send it without a signature even on a signing link (to find out
            whether the vehicle obeys unsigned commands on this link).
    """

    label: str
    command: int
    params: tuple[float, float, float, float, float, float, float]
    verify: VerifyMode | VerifyArmed | None = None
    unsigned: bool = False


@dataclass(frozen=True, slots=True)
class SendOrigin:
    latitude_e7: int
    longitude_e7: int
    altitude_mm: int


@dataclass(frozen=True, slots=True)
class ReadParameters(Answered[dict[str, float]]):
    """Read parameters by name (PARAM_REQUEST_READ, param_index -1), answered through
    ``result`` with name -> value of every parameter read by ``deadline_s`` (all of
    them, or fewer: the reading ends with what it has then).

    Attributes:
        names: Parameter names (validated, distinct).
    """

    names: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class InstallSigning(Answered[tuple[float, int]]):
    """Install a signing key on the vehicle (SETUP_SIGNING) and sign with it.

    SETUP_SIGNING has no answer: the key counts as installed once a message from the
    target arrives signed with it after the first SETUP_SIGNING went out. Until then
    unsigned and wrongly signed messages are let through; from then on only messages
    signed with the key are.

    ``result`` is resolved with (seconds from the first SETUP_SIGNING to the confirming
    message, SETUP_SIGNINGs sent), or failed with a :class:`BridgeError` that says what
    was heard instead; ``deadline_s`` is when the installation has failed.

    Attributes:
        key: The 32-byte key.
    """

    key: bytes


@dataclass(frozen=True, slots=True)
class UseWorldFrame:
    """Report poses in the world ENU frame about ``origin`` from now on."""

    origin: GeodeticPoint


Request = (
    CommandRequest
    | UseWorldFrame
    | StreamSetpoint
    | StopStream
    | ForwardPose
    | SendOrigin
    | ReadParameters
    | InstallSigning
)


class _ParameterRead:
    """I/O-thread-only state of one :class:`ReadParameters`."""

    __slots__ = ("_sends", "request", "sent_at", "values")

    def __init__(self, request: ReadParameters) -> None:
        self.request = request
        self.values: dict[str, float] = {}
        self.sent_at: dict[str, float] = {}
        self._sends: dict[str, int] = {}

    def sends_of(self, name: str) -> int:
        return self._sends.get(name, 0)

    def count_send(self, name: str) -> None:
        self._sends[name] = self._sends.get(name, 0) + 1


class _SigningInstall:
    """I/O-thread-only state of one :class:`InstallSigning`."""

    __slots__ = (
        "first_sent_at",
        "previous",
        "request",
        "sends",
        "sent_at",
        "unsigned_at_start",
        "wrong_at_start",
    )

    def __init__(
        self,
        request: InstallSigning,
        previous: tuple[bytes | None, bool, Callable[..., bool] | None],
        unsigned: int,
        wrong: int,
    ) -> None:
        self.request = request
        self.previous = previous  # (key, sign outgoing, unsigned callback) to restore
        self.sends = 0
        self.sent_at = -math.inf
        self.first_sent_at: float | None = None
        self.unsigned_at_start = unsigned
        self.wrong_at_start = wrong


def _accept_any(mav: Any, msg_id: int) -> bool:
    return True


class _ActiveCommand(ActiveCommand[CommandRequest]):
    """I/O-thread-only state of the command in progress."""

    __slots__ = ("acked_at", "heard_since_send", "mode_seen")

    def __init__(self, request: CommandRequest) -> None:
        super().__init__(request)
        self.acked_at: float | None = None
        self.heard_since_send = False  # a heartbeat came after the first send
        self.mode_seen = False  # a heartbeat after the first send showed the wanted mode


def _signing_timestamp_now() -> int:
    return int((time.time() - _SIGNING_EPOCH_UNIX_S) * 100_000)


def _open_connection(address: str, source_system: int, source_component: int) -> Any:
    conn = mavutil.mavlink_connection(
        address, source_system=source_system, source_component=source_component
    )
    # The process-wide pymavlink dialect may be MAVLink 1 (if pymavlink was imported
    # before bridges.mavlink set MAVLINK20); this link always speaks MAVLink 2.
    conn.mav = mavlink2.MAVLink(conn, srcSystem=source_system, srcComponent=source_component)
    conn.mav.robust_parsing = True
    conn.WIRE_PROTOCOL_VERSION = mavlink2.WIRE_PROTOCOL_VERSION
    conn.first_byte = False  # never let mavutil switch the process-wide dialect
    return conn


class MavlinkLink(IoThread[LinkSnapshot, Request]):
    """The I/O thread of one vehicle; created and driven by ``MavlinkBridge``.

    Args:
        vehicle_id: The mission's name of the vehicle (for errors and the thread name).
        address: pymavlink connection string.
        target_system, target_component: The autopilot's ids; everything else is ignored.
        source_system, source_component: The station's ids.
        autopilot: Which custom-mode encoding the vehicle uses.
        setpoint_rate_hz: Re-send rate of the streamed setpoint.
        signing_key: 32-byte MAVLink 2 signing key, or None.
        clock: Station monotonic clock (s).
        accept_unsigned: With a key: still let unsigned and wrongly signed messages
            through until an :class:`InstallSigning` confirms the key (a link that is
            about to install it); outgoing messages are signed either way.
        world_origin: The world origin, or None until a :class:`UseWorldFrame` gives it.
        share_origin: Give the vehicle the world origin (SET_GPS_GLOBAL_ORIGIN) while it
            reports none.

    Raises:
        BridgeError: If the connection cannot be opened.
    """

    def __init__(
        self,
        vehicle_id: str,
        address: str,
        *,
        target_system: int,
        target_component: int,
        source_system: int,
        source_component: int,
        autopilot: Autopilot,
        setpoint_rate_hz: float,
        command_timeout_s: float,
        command_retries: int,
        signing_key: bytes | None,
        clock: Callable[[], float],
        accept_unsigned: bool = False,
        world_origin: GeodeticPoint | None = None,
        share_origin: bool = False,
    ) -> None:
        try:
            self._conn = _open_connection(address, source_system, source_component)
        except Exception as e:  # pymavlink raises anything from ValueError to SerialException
            raise BridgeError(vehicle_id, f"cannot open {address!r}: {e}") from e
        super().__init__(vehicle_id, thread_name=f"mavlink-{vehicle_id}", clock=clock)
        self._target_system = target_system
        self._target_component = target_component
        self._source_system = source_system
        self._autopilot: Autopilot = autopilot
        self._command_timeout_s = command_timeout_s
        self._command_retries = command_retries
        self._mav: Any = self._conn.mav
        self._datagrams = isinstance(self._conn, mavutil.mavudp)
        if self._datagrams:
            # A burst (a parameter download, a flood of junk) must not overflow the
            # kernel's default ~200 kB; best effort, the kernel may cap it lower.
            with contextlib.suppress(OSError):
                self._conn.port.setsockopt(
                    socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER_BYTES
                )
        if signing_key is not None:
            signing = self._mav.signing
            signing.secret_key = bytes(signing_key)
            signing.sign_outgoing = True
            signing.link_id = 0
            signing.timestamp = _signing_timestamp_now()
            # Unsigned incoming is rejected, unless the key is still to be installed.
            signing.allow_unsigned_callback = _accept_any if accept_unsigned else None
        self._send_lock = threading.Lock()

        # ---- everything below is owned by the I/O thread --------------------------
        self._last_heartbeat_s: float | None = None
        self._custom_mode: int | None = None
        self._mode = FlightMode.OTHER
        self._mode_name = "UNKNOWN"
        self._armed = False
        self._landed: bool | None = None
        self._landed_state_takeoff = False
        self._ekf_flags: int | None = None
        self._gps_problem: str | None = None
        self._prearm_ok: bool | None = None
        self._battery_fraction: float | None = None
        self._battery_voltage_v: float | None = None
        self._pose: Pose | None = None
        self._home_amsl_m: float | None = None
        self._home_amsl_time_s: float | None = None
        self._armed_since_s: float | None = None
        self._stream: SetpointStream[codec.SetpointWire] = SetpointStream(1.0 / setpoint_rate_hz)
        self._next_heartbeat_s = -math.inf
        self._commands: CommandQueue[CommandRequest, _ActiveCommand] = CommandQueue(
            _ActiveCommand, self._answer
        )
        self._param_reads: list[_ParameterRead] = []
        self._install: _SigningInstall | None = None
        # The world frame: the vehicle's EKF origin, the world's, and the map between.
        self._share_origin = share_origin
        self._world_origin = world_origin
        self._ekf_origin: GeodeticPoint | None = None
        self._transform: FrameTransform | None = None
        self._origin_heard_s = -math.inf  # last GPS_GLOBAL_ORIGIN
        self._origin_shared_s: float | None = None  # last SET_GPS_GLOBAL_ORIGIN
        self._first_origin_request_s: float | None = None
        self._next_origin_request_s = -math.inf
        self._next_home_request_s = -math.inf
        self._home_requested_for_arming: float | None = None
        self._home: GeodeticPoint | None = None
        self._home_local_ned_m: tuple[float, float, float] | None = None
        self._home_enu_m: FloatArray | None = None
        self._home_mismatch_m: float | None = None
        self._dropped_origin: GeodeticPoint | None = None  # dropped for a HOME_POSITION
        self._home_check = True
        self._gps_altitude_amsl_m: float | None = None
        self._counts = dict.fromkeys(
            (
                "messages_received",
                "heartbeats_received",
                "foreign_messages",
                "rejected_messages",
                "parse_errors",
                "unknown_messages",
                "signature_errors",
                "io_errors",
                "heartbeats_sent",
                "commands_sent",
                "commands_retried",
                "signed_messages",
                "poses_withheld",
                "origin_requests",
                "origins_shared",
                "frame_mismatches",
            ),
            0,
        )
        self.snapshot = self._build_snapshot(clock(), alive=True)

    # ---- called from other threads -----------------------------------------------

    def stop(self, join_timeout_s: float) -> None:
        """Stop the thread (joined within ``join_timeout_s``) and close the connection."""
        super().stop(join_timeout_s)
        try:
            self._conn.close()
        except OSError as e:
            _log.debug("%s: close: %s", self.vehicle_id, e)

    # ---- the I/O thread -------------------------------------------------------------

    def _service(self, now: float) -> None:
        self._service_heartbeat(now)
        self._service_setpoint(now)
        self._service_command(now)
        self._service_world_frame(now)
        self._service_parameters(now)
        self._service_install(now)

    def _fail_work(self, error: BridgeError) -> None:
        self._commands.fail(error)
        for read in self._param_reads:
            self._answer(read.request.result, None, error)
        self._param_reads = []
        if self._install is not None:
            self._answer(self._install.request.result, None, error)
            self._install = None

    def _apply(self, request: Request, now: float) -> None:
        if isinstance(request, CommandRequest):
            self._commands.submit(request)
        elif isinstance(request, StreamSetpoint):
            self._start_or_update_stream(request.setpoint, now)
        elif isinstance(request, StopStream):
            self._stream.stop()
        elif isinstance(request, ForwardPose):
            self._send_vision(request.pose)
        elif isinstance(request, ReadParameters):
            if request.result.set_running_or_notify_cancel():
                self._param_reads.append(_ParameterRead(request))
        elif isinstance(request, InstallSigning):
            self._start_install(request)
        elif isinstance(request, UseWorldFrame):
            self._set_world_origin(request.origin)
        elif isinstance(request, SendOrigin):
            self._send(
                self._mav.set_gps_global_origin_encode(
                    self._target_system,
                    request.latitude_e7,
                    request.longitude_e7,
                    request.altitude_mm,
                    int(time.time() * 1e6),
                )
            )

    def _descriptors(self) -> Sequence[Any] | None:
        fd = self._conn.fd
        return None if fd is None else (fd,)

    def _io_error(self, what: str, error: OSError | ValueError) -> None:
        self._counts["io_errors"] += 1
        _log.debug("%s: %s: %s", self.vehicle_id, what, error)

    def _next_wakeup(self, now: float) -> float:
        wake = min(self._next_heartbeat_s, self._stream.next_s, now + MAX_IDLE_S)
        active = self._commands.active
        if active is not None:
            wake = min(wake, active.request.deadline_s)
            if active.acked_at is None:
                wake = min(wake, active.sent_at + self._command_timeout_s)
        return wake

    # ---- receiving -----------------------------------------------------------------

    def _receive(self) -> None:
        for _ in range(MAX_DATAGRAMS_PER_CYCLE):
            try:
                data = self._conn.recv()
            except OSError as e:
                self._counts["io_errors"] += 1
                _log.debug("%s: recv: %s", self.vehicle_id, e)
                return
            if not data:
                return
            self._feed(data, self._clock())

    def _feed(self, data: bytes | bytearray | str, now: float) -> None:
        if isinstance(data, str):
            data = data.encode("latin-1")
        try:
            messages = self._mav.parse_buffer(data) or []
        except Exception as e:  # junk must never reach the loop: count it, resync
            self._counts["parse_errors"] += 1
            _log.debug("%s: parse: %r", self.vehicle_id, e)
            self._reset_parser()
            return
        for msg in messages:
            self._handle(msg, now)
        if self._datagrams and self._mav.buf_len() > 0:
            # MAVLink over UDP never splits a packet across datagrams: a leftover is a
            # truncated or bogus packet. Drop it so it cannot swallow the next datagram.
            self._counts["parse_errors"] += 1
            self._reset_parser()

    def _reset_parser(self) -> None:
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _handle(self, msg: Any, now: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._counts["parse_errors"] += 1
            if "signature" in str(getattr(msg, "reason", "")):
                self._counts["signature_errors"] += 1
            return
        if mtype.startswith("UNKNOWN"):
            # An id outside the dialect: pymavlink cannot check its CRC, so it may well
            # be junk. Never a sign of life.
            self._counts["unknown_messages"] += 1
            return
        if (
            msg.get_srcSystem() != self._target_system
            or msg.get_srcComponent() != self._target_component
        ):
            self._counts["foreign_messages"] += 1
            return
        self._counts["messages_received"] += 1
        self._last_heartbeat_s = now  # any message from the autopilot is a sign of life
        if msg.get_signed():
            self._counts["signed_messages"] += 1
            if self._install is not None and self._install.first_sent_at is not None:
                self._finish_install(now, None)
        handler = self._HANDLERS.get(mtype)
        if handler is not None:
            handler(self, msg, now)

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        self._counts["heartbeats_received"] += 1
        self._custom_mode = int(msg.custom_mode)
        self._mode, self._mode_name = decode_mode(self._autopilot, self._custom_mode)
        self._armed = bool(msg.base_mode & codec.MAV_MODE_FLAG_SAFETY_ARMED)
        if not self._armed:
            self._armed_since_s = None
        elif self._armed_since_s is None:
            self._armed_since_s = now
        active = self._commands.active
        if active is None or active.sends == 0:
            return
        if active.acked_at is not None:
            self._check_verify(active, now)
            return
        # Before the ACK: autopilots often send a heartbeat with the new state first.
        active.heard_since_send = True
        verify = active.request.verify
        if isinstance(verify, VerifyMode) and verify.request.matches(
            self._autopilot, self._custom_mode
        ):
            active.mode_seen = True

    def _on_local_position_ned(self, msg: Any, now: float) -> None:
        transform = self._transform if self._frame_known() else None
        if transform is None:
            # In the vehicle's own frame, which the world's is not known to be: none.
            self._counts["poses_withheld"] += 1
            return
        pose = codec.pose_from_local_position_ned(
            msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, time_s=now, transform=transform
        )
        if pose is None:
            self._counts["rejected_messages"] += 1
            return
        self._pose = pose

    def _on_sys_status(self, msg: Any, now: float) -> None:
        self._prearm_ok = codec.prearm_ok(
            msg.onboard_control_sensors_present,
            msg.onboard_control_sensors_enabled,
            msg.onboard_control_sensors_health,
        )
        voltage = codec.sys_status_voltage(msg.voltage_battery)
        if voltage is not None:
            self._battery_voltage_v = voltage
        fraction = codec.battery_fraction(msg.battery_remaining)
        if fraction is not None:
            self._battery_fraction = fraction

    def _on_battery_status(self, msg: Any, now: float) -> None:
        if msg.id != 0:
            return  # the first battery is the one SYS_STATUS summarises
        voltage = codec.battery_status_voltage(list(msg.voltages), list(msg.voltages_ext))
        if voltage is not None:
            self._battery_voltage_v = voltage
        fraction = codec.battery_fraction(msg.battery_remaining)
        if fraction is not None:
            self._battery_fraction = fraction

    def _on_extended_sys_state(self, msg: Any, now: float) -> None:
        self._landed = codec.landed_from_state(msg.landed_state)
        self._landed_state_takeoff = codec.taking_off_from_state(msg.landed_state)

    def _on_gps_raw_int(self, msg: Any, now: float) -> None:
        self._gps_problem = codec.gps_fix_problem(int(msg.fix_type), int(msg.satellites_visible))
        # The ground's altitude, for an origin shared with the vehicle (see _share_origin).
        fixed = int(msg.fix_type) >= codec.GPS_FIX_3D and math.isfinite(msg.alt)
        self._gps_altitude_amsl_m = msg.alt / 1000.0 if fixed else None

    def _on_ekf_flags(self, msg: Any, now: float) -> None:
        self._ekf_flags = int(msg.flags)

    def _on_global_position_int(self, msg: Any, now: float) -> None:
        self._home_amsl_m = (msg.alt - msg.relative_alt) / 1000.0
        self._home_amsl_time_s = now

    def _on_gps_global_origin(self, msg: Any, now: float) -> None:
        origin = codec.geodetic_from_wire(msg.latitude, msg.longitude, msg.altitude)
        if origin is None:
            self._counts["rejected_messages"] += 1
            return
        self._origin_heard_s = now
        if origin != self._ekf_origin:
            if self._ekf_origin is not None:
                _log.info("%s: EKF origin %s -> %s", self.vehicle_id, self._ekf_origin, origin)
            self._ekf_origin = origin
            self._pose = None  # converted from the old origin
            self._update_transform()
            self._next_home_request_s = now  # cross-check the new origin

    def _on_home_position(self, msg: Any, now: float) -> None:
        home = codec.geodetic_from_wire(msg.latitude, msg.longitude, msg.altitude)
        if home is None:
            self._counts["rejected_messages"] += 1
            return
        self._home = home
        self._home_local_ned_m = (float(msg.x), float(msg.y), float(msg.z))
        self._update_transform()
        transform = self._transform
        if transform is None or not self._frame_known():
            return
        mismatch = codec.home_mismatch_m(home, self._home_local_ned_m, transform)
        self._home_mismatch_m = mismatch
        if mismatch > HOME_MISMATCH_TOLERANCE_M and self._ekf_origin == self._dropped_origin:
            # Asked again, the vehicle gives the same origin: its HOME_POSITION disagrees
            # with itself (a firmware that leaves x, y, z unset), not with a moved frame.
            # Dropping the origin again would only make the pose flicker.
            if self._home_check:
                _log.warning(
                    "%s: HOME_POSITION stays %.2f m off in the frame of its EKF origin %s: "
                    "not cross-checking it",
                    self.vehicle_id,
                    mismatch,
                    self._ekf_origin,
                )
            self._home_check = False
        if self._home_check and mismatch > HOME_MISMATCH_TOLERANCE_M:
            # The vehicle's frame has moved since its origin was learnt (PX4 takes any
            # SET_GPS_GLOBAL_ORIGIN): no pose until the origin is learnt again.
            _log.warning(
                "%s: HOME_POSITION is %.2f m off in the frame of EKF origin %s: asking again",
                self.vehicle_id,
                mismatch,
                self._ekf_origin,
            )
            self._counts["frame_mismatches"] += 1
            self._dropped_origin = self._ekf_origin
            self._ekf_origin = None
            self._home = None
            self._pose = None
            self._update_transform()
            self._next_origin_request_s = now

    def _on_param_value(self, msg: Any, now: float) -> None:
        if not self._param_reads:
            return
        name = params.param_id_from_wire(msg.param_id)
        value = params.param_value_from_wire(
            self._autopilot, int(msg.param_type), params.value_field(msg.get_msgbuf())
        )
        if value is None:  # a 64-bit type or a non-finite float: stays unread
            self._counts["rejected_messages"] += 1
            return
        for read in self._param_reads:
            if name in read.sent_at:
                read.values[name] = value

    def _on_command_ack(self, msg: Any, now: float) -> None:
        active = self._commands.active
        if active is None or msg.command != active.request.command:
            return
        if msg.target_system not in (0, self._source_system):
            return  # an answer to another ground station
        result = int(msg.result)
        if result == MAV_RESULT_ACCEPTED:
            if active.acked_at is None:
                active.acked_at = now
                if active.request.verify is None:
                    self._commands.finish(active, None)
                elif active.heard_since_send:
                    self._check_verify(active, now)  # the state may show it already
        elif result == MAV_RESULT_IN_PROGRESS:
            active.sent_at = now  # still working on it: do not resend yet
        else:
            name = MAV_RESULT_NAMES.get(result, str(result))
            self._commands.finish(
                active,
                CommandRejected(self.vehicle_id, f"{active.request.label} refused: {name}"),
            )

    _HANDLERS: ClassVar[Mapping[str, Callable[[MavlinkLink, Any, float], None]]] = {
        "HEARTBEAT": _on_heartbeat,
        "LOCAL_POSITION_NED": _on_local_position_ned,
        "SYS_STATUS": _on_sys_status,
        "BATTERY_STATUS": _on_battery_status,
        "EXTENDED_SYS_STATE": _on_extended_sys_state,
        "GPS_RAW_INT": _on_gps_raw_int,
        "EKF_STATUS_REPORT": _on_ekf_flags,
        "ESTIMATOR_STATUS": _on_ekf_flags,
        "GLOBAL_POSITION_INT": _on_global_position_int,
        "GPS_GLOBAL_ORIGIN": _on_gps_global_origin,
        "HOME_POSITION": _on_home_position,
        "COMMAND_ACK": _on_command_ack,
        "PARAM_VALUE": _on_param_value,
    }

    # ---- commands --------------------------------------------------------------------

    def _check_verify(self, active: _ActiveCommand, now: float) -> None:
        verify = active.request.verify
        assert active.acked_at is not None
        if isinstance(verify, VerifyArmed):
            if self._armed == verify.armed:
                self._commands.finish(active, None)
        elif isinstance(verify, VerifyMode):
            assert self._custom_mode is not None
            since_ack = now - active.acked_at
            if verify.request.matches(self._autopilot, self._custom_mode):
                active.mode_seen = True
                if since_ack >= verify.settle_s:
                    self._commands.finish(active, None)
            elif active.mode_seen or since_ack > MODE_ACK_GRACE_S:
                self._commands.finish(
                    active,
                    CommandRejected(
                        self.vehicle_id,
                        f"{active.request.label}: acknowledged, but the vehicle reports "
                        f"{self._mode_name} {since_ack:.2f} s later (mode reverted)",
                    ),
                )

    def _service_command(self, now: float) -> None:
        active = self._commands.current()
        if active is None:
            return
        request = active.request
        if now >= request.deadline_s:
            if active.acked_at is not None:
                reason = "acknowledged but not confirmed by the heartbeat in time"
            else:
                reason = f"no COMMAND_ACK after {active.sends} send(s)"
            self._commands.finish(
                active, CommandTimeout(self.vehicle_id, f"{request.label}: {reason}")
            )
            self._service_command(now)  # start the next one right away
            return
        if active.acked_at is not None or now - active.sent_at < self._command_timeout_s:
            return
        if active.sends > self._command_retries:
            self._commands.finish(
                active,
                CommandTimeout(
                    self.vehicle_id, f"{request.label}: no COMMAND_ACK after {active.sends} sends"
                ),
            )
            self._service_command(now)
            return
        if active.sends > 0:
            self._counts["commands_retried"] += 1
        try:
            msg = self._mav.command_long_encode(
                self._target_system,
                self._target_component,
                request.command,
                min(active.sends, 255),
                *request.params,
            )
        except (struct.error, TypeError, ValueError, OverflowError) as e:
            self._commands.finish(
                active, BridgeError(self.vehicle_id, f"{request.label}: cannot encode: {e}")
            )
            return
        self._send(msg, unsigned=request.unsigned)
        self._counts["commands_sent"] += 1
        active.sends += 1
        active.sent_at = now

    # ---- parameters --------------------------------------------------------------

    def _service_parameters(self, now: float) -> None:
        """Send PARAM_REQUEST_READs, at most :data:`PARAM_READS_IN_FLIGHT` unanswered at
        once, each resent every ``command_timeout_s`` up to ``command_retries`` times;
        answer a read once every name is read or given up, or at its deadline."""
        timeout = self._command_timeout_s
        max_sends = self._command_retries + 1
        for read in list(self._param_reads):
            names = read.request.names
            open_names = [n for n in names if n not in read.values]
            waiting = [
                n for n in open_names if n in read.sent_at and now - read.sent_at[n] < timeout
            ]
            exhausted = all(read.sends_of(n) >= max_sends for n in open_names)
            if now >= read.request.deadline_s or not open_names or (exhausted and not waiting):
                self._param_reads.remove(read)
                self._answer(read.request.result, dict(read.values), None)
                continue
            due = [n for n in open_names if n not in waiting and read.sends_of(n) < max_sends]
            due.sort(key=lambda n: read.sent_at.get(n, -math.inf))  # never sent first
            for name in due[: max(0, PARAM_READS_IN_FLIGHT - len(waiting))]:
                self._send(
                    self._mav.param_request_read_encode(
                        self._target_system,
                        self._target_component,
                        params.param_id_to_wire(name),
                        -1,
                    )
                )
                read.sent_at[name] = now
                read.count_send(name)

    # ---- signing -----------------------------------------------------------------

    def _start_install(self, request: InstallSigning) -> None:
        if not request.result.set_running_or_notify_cancel():
            return
        if self._install is not None:
            self._answer(
                request.result, None, BridgeError(self.vehicle_id, "a key is being installed")
            )
            return
        signing = self._mav.signing
        self._install = _SigningInstall(
            request,
            (signing.secret_key, signing.sign_outgoing, signing.allow_unsigned_callback),
            int(signing.unsigned_count),
            int(signing.badsig_count),
        )
        if signing.secret_key != request.key:
            signing.stream_timestamps.clear()  # streams of another key mean nothing now
        signing.secret_key = bytes(request.key)
        signing.sign_outgoing = True
        signing.link_id = 0
        signing.timestamp = max(int(signing.timestamp or 0), _signing_timestamp_now())
        # Until the vehicle signs with the key, hear what it sends unsigned (it has no
        # key yet) or signed with another key (so that the failure can say so).
        signing.allow_unsigned_callback = _accept_any

    def _service_install(self, now: float) -> None:
        install = self._install
        if install is None:
            return
        waited = now - install.sent_at >= self._command_timeout_s
        # Like a command: sent at most command_retries + 1 times, each given its timeout.
        if now >= install.request.deadline_s or (waited and install.sends > self._command_retries):
            error = CommandTimeout(self.vehicle_id, self._install_failure(install, now))
            self._finish_install(now, error)
            return
        if not waited:
            return
        if install.sends > 0 and self._armed:
            self._finish_install(
                now,
                CommandRejected(
                    self.vehicle_id,
                    "signing: the vehicle is armed, and ArduPilot refuses SETUP_SIGNING while "
                    'armed ("Won\'t setup signing when armed"): install the key on the ground',
                ),
            )
            return
        signing = self._mav.signing
        # The vehicle takes this as its own timestamp (ArduPilot: plus a minute) and
        # refuses new signed streams older than a minute behind it: never in the future.
        initial = max(int(signing.timestamp), _signing_timestamp_now())
        self._send(
            self._mav.setup_signing_encode(
                self._target_system, self._target_component, list(install.request.key), initial
            )
        )
        install.sends += 1
        install.sent_at = now
        if install.first_sent_at is None:
            install.first_sent_at = now

    def _install_failure(self, install: _SigningInstall, now: float) -> str:
        signing = self._mav.signing
        wrong = int(signing.badsig_count) - install.wrong_at_start
        unsigned = int(signing.unsigned_count) - install.unsigned_at_start - wrong
        since = now if install.first_sent_at is None else install.first_sent_at
        heard = (
            f"signing: no message signed with the key within {now - since:.1f} s of the "
            f"first SETUP_SIGNING ({install.sends} sent)"
        )
        if wrong > 0:
            return (
                f"{heard}; {wrong} messages were signed with another key: the vehicle holds "
                "another key, and takes a new one only signed with that key or over its first "
                "MAVLink channel (ArduPilot: SERIAL0, the USB port)"
            )
        if unsigned > 0:
            return (
                f"{heard}; it still sends unsigned ({unsigned} messages): it ignored "
                "SETUP_SIGNING (PX4 up to v1.16 has no MAVLink signing; on ArduPilot, "
                "MAVn_OPTIONS bit 0 turns signing off for a link)"
            )
        return f"{heard}; nothing was heard from it meanwhile"

    def _finish_install(self, now: float, error: BridgeError | None) -> None:
        install = self._install
        assert install is not None
        self._install = None
        signing = self._mav.signing
        if error is None:
            signing.allow_unsigned_callback = None  # from now on only signed with the key
            first = now if install.first_sent_at is None else install.first_sent_at
            self._answer(install.request.result, (now - first, install.sends), None)
            return
        signing.secret_key, signing.sign_outgoing, signing.allow_unsigned_callback = (
            install.previous
        )
        self._answer(install.request.result, None, error)

    # ---- the world frame ------------------------------------------------------------

    def _frame_known(self) -> bool:
        """Both origins known, and the EKF origin reported after the last one shared."""
        if self._transform is None:
            return False
        shared = self._origin_shared_s
        return shared is None or self._origin_heard_s >= shared + ORIGIN_SETTLE_S

    def _set_world_origin(self, origin: GeodeticPoint) -> None:
        if origin == self._world_origin:
            return
        self._world_origin = origin
        self._pose = None  # in the old world frame, if any
        self._update_transform()

    def _update_transform(self) -> None:
        ekf, world = self._ekf_origin, self._world_origin
        if ekf is None or world is None:
            self._transform = None
        else:
            old = self._transform
            if old is None or old.ekf_origin != ekf or old.world_origin != world:
                self._transform = FrameTransform(ekf, world)
        home = self._home
        self._home_enu_m = None if home is None or world is None else geodetic_to_enu(home, world)

    def _service_world_frame(self, now: float) -> None:
        """Ask for the EKF origin and the home until known (and the origin again now and
        then, the home after each arming), and share the world origin where allowed."""
        active = self._commands.active
        if active is not None and active.request.command == MAV_CMD_REQUEST_MESSAGE:
            return  # its COMMAND_ACK could not be told from ours
        if now >= self._next_origin_request_s:
            self._request_message(MSG_GPS_GLOBAL_ORIGIN)
            if self._first_origin_request_s is None:
                self._first_origin_request_s = now
            known = self._frame_known()
            self._next_origin_request_s = now + (
                ORIGIN_REFRESH_PERIOD_S if known else ORIGIN_REQUEST_PERIOD_S
            )
        armed_since = self._armed_since_s
        if armed_since is not None and self._home_requested_for_arming != armed_since:
            # Both autopilots set the home again when they arm.
            self._home_requested_for_arming = armed_since
            self._next_home_request_s = min(self._next_home_request_s, now + 1.0)
        if now >= self._next_home_request_s and self._ekf_origin is not None:
            self._request_message(MSG_HOME_POSITION)
            self._next_home_request_s = (
                math.inf if self._home is not None else now + ORIGIN_REQUEST_PERIOD_S
            )
        self._share_world_origin(now)

    def _share_world_origin(self, now: float) -> None:
        world = self._world_origin
        first = self._first_origin_request_s
        if (
            not self._share_origin
            or world is None
            or self._ekf_origin is not None
            or first is None
            or now - first < ORIGIN_REQUEST_PERIOD_S  # it has had time to say it has one
        ):
            return
        last = self._origin_shared_s
        if last is not None and now - last < ORIGIN_SHARE_PERIOD_S:
            return
        # ArduCopter takes the given altitude for that of its local z = 0, which stays
        # where its barometer started (measured): give it the ground's altitude from its
        # GPS if it has a fix, so that the frame it reports is the frame it flies in.
        altitude = self._gps_altitude_amsl_m
        shared = GeodeticPoint(
            world.latitude_deg,
            world.longitude_deg,
            world.altitude_amsl_m if altitude is None else altitude,
        )
        latitude_e7, longitude_e7, altitude_mm = shared.to_mavlink()
        self._send(
            self._mav.set_gps_global_origin_encode(
                self._target_system, latitude_e7, longitude_e7, altitude_mm, int(time.time() * 1e6)
            )
        )
        self._counts["origins_shared"] += 1
        self._origin_shared_s = now
        self._next_origin_request_s = min(self._next_origin_request_s, now + ORIGIN_SETTLE_S)

    def _request_message(self, message_id: int) -> None:
        """A REQUEST_MESSAGE of our own, outside the command queue: nobody waits for it,
        and it is sent again until the message comes (its ACK is not looked at)."""
        self._send(
            self._mav.command_long_encode(
                self._target_system,
                self._target_component,
                MAV_CMD_REQUEST_MESSAGE,
                0,
                float(message_id),
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            )
        )
        self._counts["origin_requests"] += 1

    # ---- periodic sends ----------------------------------------------------------

    def _send(self, msg: Any, *, unsigned: bool = False) -> None:
        signing = self._mav.signing
        sign = signing.sign_outgoing
        if sign:
            # pymavlink only adds 1 per packet: keep the timestamp on the wall clock, or a
            # vehicle that reboots would see a stream over a minute old and reject it.
            signing.timestamp = max(signing.timestamp, _signing_timestamp_now())
        try:
            with self._send_lock:  # pymavlink's send() has no lock of its own
                signing.sign_outgoing = sign and not unsigned
                try:
                    self._mav.send(msg)
                finally:
                    signing.sign_outgoing = sign
        except OSError as e:
            self._counts["io_errors"] += 1
            _log.debug("%s: send: %s", self.vehicle_id, e)

    def _service_heartbeat(self, now: float) -> None:
        if now < self._next_heartbeat_s:
            return
        self._send(
            self._mav.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)
        )
        self._counts["heartbeats_sent"] += 1
        self._next_heartbeat_s = next_on_grid(self._next_heartbeat_s, HEARTBEAT_PERIOD_S, now)

    def _start_or_update_stream(self, setpoint: Setpoint, now: float) -> None:
        try:
            wire = codec.setpoint_to_wire(setpoint, self._transform)
        except ValueError as e:  # the bridge checked already; never put it on the wire
            self._counts["rejected_messages"] += 1
            _log.error("%s: setpoint dropped: %s", self.vehicle_id, e)
            return
        self._stream.update(wire, now)

    def _service_setpoint(self, now: float) -> None:
        wire = self._stream.due(now)
        if wire is None:
            return
        self._send(
            self._mav.set_position_target_local_ned_encode(
                int(now * 1000.0) & 0xFFFFFFFF,
                self._target_system,
                self._target_component,
                codec.MAV_FRAME_LOCAL_NED,
                wire.type_mask,
                0.0,
                0.0,
                0.0,
                *wire.velocity_ned_mps,
                *wire.accel_ned_mps2,
                wire.yaw_ned_rad,
                0.0,
            )
        )
        self._stream.advance(now)

    def _send_vision(self, pose: Pose) -> None:
        try:
            usec, position_ned, yaw_ned = codec.vision_fields(pose)
        except ValueError as e:
            self._counts["rejected_messages"] += 1
            _log.error("%s: pose not forwarded: %s", self.vehicle_id, e)
            return
        covariance = [math.nan] + [0.0] * 20  # NaN first: covariance unknown
        self._send(
            self._mav.vision_position_estimate_encode(
                usec, *position_ned, 0.0, 0.0, yaw_ned, covariance, 0
            )
        )

    # ---- publishing ------------------------------------------------------------------

    def _estimator_problems(self) -> tuple[str, ...]:
        """What the estimator lacks, in the autopilot's own terms (() when ready)."""
        if self._ekf_flags is not None:
            return codec.estimator_problems(self._ekf_flags, self._autopilot)
        if self._prearm_ok:
            return ()
        report = "EKF_STATUS_REPORT" if self._autopilot == "ardupilot" else "ESTIMATOR_STATUS"
        if self._prearm_ok is None:
            return (f"no {report} yet",)
        return (f"no {report} yet, SYS_STATUS pre-arm checks failing",)

    def _not_ready(self, estimator: tuple[str, ...]) -> tuple[str, ...]:
        """Everything the vehicle still lacks: the estimator's problems, the GPS fix
        where the estimator has no absolute position (with a position from elsewhere
        the GPS does not matter), and the pose stream."""
        out = list(estimator)
        if self._gps_problem is not None and (
            self._ekf_flags is None or not self._ekf_flags & codec.EKF_POS_HORIZ_ABS
        ):
            out.append(self._gps_problem)
        if self._ekf_origin is None:
            out.append("no EKF origin (GPS_GLOBAL_ORIGIN)")
        elif self._world_origin is None:
            out.append("world origin not known yet")
        elif not self._frame_known():
            out.append("EKF origin just changed: waiting for it to settle")
        elif self._pose is None:
            out.append("no LOCAL_POSITION_NED yet")
        return tuple(out)

    def _taking_off(self) -> bool:
        if self._autopilot == "px4" and self._custom_mode is not None:
            main, sub = px4_split(self._custom_mode)
            if main == PX4_MAIN_AUTO and sub == PX4_SUB_TAKEOFF:
                return True
        return self._landed_state_takeoff

    def _build_snapshot(self, now: float, *, alive: bool) -> LinkSnapshot:
        estimator = self._estimator_problems()
        telemetry = Telemetry(
            vehicle_id=self.vehicle_id,
            pose=self._pose,
            mode=self._mode,
            mode_name=self._mode_name,
            armed=self._armed,
            landed=(not self._armed) if self._landed is None else self._landed,
            ready=not estimator,
            battery_fraction=self._battery_fraction,
            battery_voltage_v=self._battery_voltage_v,
            last_heartbeat_s=self._last_heartbeat_s,
            link_ok=False,  # computed by the reader from the heartbeat age
            setpoints_sent=self._stream.sent,
            max_setpoint_gap_s=self._stream.max_gap_s,
            time_s=now,
            not_ready=self._not_ready(estimator),
            taking_off=self._taking_off(),
            frame_known=self._frame_known(),
            ekf_origin=self._ekf_origin,
            home_enu_m=self._home_enu_m,
        )
        stats = MavlinkStats(
            **self._counts,
            wrongly_signed=int(self._mav.signing.badsig_count),
            ekf_flags=self._ekf_flags,
            streaming_since_s=self._stream.since_s,
            home_altitude_amsl_m=self._home_amsl_m,
            home_altitude_time_s=self._home_amsl_time_s,
            armed_since_s=self._armed_since_s,
            home_mismatch_m=self._home_mismatch_m,
            time_s=now,
        )
        return LinkSnapshot(telemetry, stats, alive)


__all__ = [
    "PARAM_READS_IN_FLIGHT",
    "CommandRequest",
    "InstallSigning",
    "LinkSnapshot",
    "MavlinkLink",
    "MavlinkStats",
    "ReadParameters",
    "SendOrigin",
    "UseWorldFrame",
    "VerifyArmed",
    "VerifyMode",
]
