"""`MavlinkBridge`: one ArduCopter or PX4 vehicle behind the :class:`VehicleBridge` protocol.

The bridge is the caller-side half: it validates arguments, turns each method into a
request for the vehicle's I/O thread (:class:`~bridges.mavlink.link.MavlinkLink`) and
waits for the answer with a deadline. It never touches the socket.

Timings, all from the station clock:

* ``set_mode`` returns once the vehicle has acknowledged the change and every HEARTBEAT
  since shows the new mode, the last of them at least ``mode_settle_s`` (default 1.0 s)
  after the ACK: with ArduPilot's 1 Hz heartbeat that is 1-2 s. A heartbeat showing
  another mode after the ACK raises :class:`CommandRejected` ("mode reverted"), as a
  real ArduCopter reverts GUIDED while its estimator has no position. A heartbeat with
  the old mode in the first 0.3 s after the ACK is forgiven (it may have been built
  before the switch) unless the new mode was already shown since the command was sent.
  For PX4 OFFBOARD, hover setpoints are streamed for ``PX4_OFFBOARD_PRESTREAM_S``
  (1.0 s) first, unless a stream is running already.
* ``arm`` and ``kill`` return once acknowledged and a heartbeat shows the armed flag
  set (cleared); the heartbeat that autopilots send with the change, even just before
  the ACK, counts.
* ``takeoff`` and the SET_MESSAGE_INTERVAL requests of ``connect`` return on the ACK.
* Every command is resent each ``command_timeout_s`` without an ACK (``confirmation``
  0, 1, 2, ...), at most ``command_retries`` times, never beyond the method's
  ``timeout_s``. When a command is answered, ``telemetry()`` already shows the state
  that decided it.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Literal, cast

from bridges.base import (
    BridgeError,
    CommandRejected,
    CommandTimeout,
    FlightMode,
    LinkLost,
    Pose,
    Setpoint,
    SigningSetup,
    Telemetry,
    VehicleBridge,
)
from bridges.iothread import ForwardPose, StopStream, StreamSetpoint
from bridges.kinds import BridgeSettings
from bridges.mavlink import codec, params
from bridges.mavlink.link import (
    CommandRequest,
    InstallSigning,
    LinkSnapshot,
    MavlinkLink,
    MavlinkStats,
    ReadParameters,
    SendOrigin,
    UseWorldFrame,
    VerifyArmed,
    VerifyMode,
)
from bridges.mavlink.modes import mode_request
from groundstation.geodesy import GeodeticPoint

MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
FORCE_DISARM_MAGIC = 21196.0

MSG_SYS_STATUS = 1
MSG_GPS_RAW_INT = 24
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_BATTERY_STATUS = 147
MSG_EKF_STATUS_REPORT = 193
MSG_ESTIMATOR_STATUS = 230
MSG_EXTENDED_SYS_STATE = 245
STATUS_RATE_HZ = 2.0
UNSIGNED_PROBE_S = 1.5
"""How long an unsigned probe command waits for an answer after a key is installed."""

PX4_OFFBOARD_PRESTREAM_S = 1.0
CLOSE_JOIN_TIMEOUT_S = 2.0


class MavlinkBridge:
    """One MAVLink vehicle (ArduCopter or PX4) as the station sees it.

    Every method is safe to call from any thread. The wire is MAVLink 2 whatever the
    process-wide pymavlink dialect is (the connection gets its own
    ``pymavlink.dialects.v20.ardupilotmega`` parser).

    Args:
        vehicle_id: The mission's name of the vehicle.
        address: pymavlink connection string, e.g. ``"udpout:127.0.0.1:14560"`` (the
            vehicle is a UDP server answering the last sender) or
            ``"udpin:127.0.0.1:14550"``. One connection per vehicle.
        target_system: The autopilot's system id; other systems are ignored.
        target_component: The autopilot's component id.
        source_system: The station's system id (ArduPilot listens to 255 by default).
        source_component: The station's component id (190: MAV_COMP_ID_MISSIONPLANNER).
        autopilot: ``"ardupilot"`` (ArduCopter modes) or ``"px4"``.
        setpoint_rate_hz: Re-send rate of the streamed setpoint (Hz).
        pose_rate_hz: Requested LOCAL_POSITION_NED rate (Hz).
        link_timeout_s: ``link_ok`` is false when the last sign of life (any valid
            message from the autopilot, heartbeat or not) is older than this (s).
        command_timeout_s: Wait for a COMMAND_ACK before a resend (s).
        command_retries: Resends of an unacknowledged command.
        signing_key: 32-byte MAVLink 2 signing key: every outgoing message is signed
            and unsigned or wrongly signed incoming messages are dropped. None: no
            signing.
        clock: Station monotonic clock (s); every time in telemetry is on it.
        mode_settle_s: How long a new mode must be shown after its ACK (s).
        install_signing: ``connect`` installs ``signing_key`` on the vehicle
            (:meth:`setup_signing`) before anything else: the key goes over this link
            in clear, so only over a link you trust (USB, a cable, a simulator on this
            host). Until it is confirmed the link hears unsigned traffic too.
        world_origin: The world origin (the same for every vehicle of a flight), or None
            until :meth:`use_world_frame` gives it. Poses are reported in the world ENU
            frame about it, converted from the vehicle's NED about its own EKF origin
            (learnt from GPS_GLOBAL_ORIGIN, asked for with REQUEST_MESSAGE until known):
            until both origins are known ``telemetry().pose`` is None and
            ``frame_known`` False.
        share_origin: While the vehicle reports no EKF origin, give it the world's
            (SET_GPS_GLOBAL_ORIGIN, resent every 2 s until it reports one). A vehicle
            with an origin of its own keeps it.

    Attributes:
        vehicle_id: The mission's name of the vehicle. The other arguments are kept
            under their own names (``address``, ``target_system``, ``autopilot``, ...).

    Raises:
        ValueError: If an argument is out of range.
    """

    def __init__(
        self,
        vehicle_id: str,
        address: str,
        *,
        target_system: int,
        target_component: int = 1,
        source_system: int = 255,
        source_component: int = 190,
        autopilot: Literal["ardupilot", "px4"] = "ardupilot",
        setpoint_rate_hz: float = 20.0,
        pose_rate_hz: float = 50.0,
        link_timeout_s: float = 1.5,
        command_timeout_s: float = 0.5,
        command_retries: int = 5,
        signing_key: bytes | None = None,
        clock: Callable[[], float] = time.monotonic,
        mode_settle_s: float = 1.0,
        install_signing: bool = False,
        world_origin: GeodeticPoint | None = None,
        share_origin: bool = False,
    ) -> None:
        if not 1 <= target_system <= 255:
            raise ValueError(f"target_system must be in 1..255, got {target_system}")
        for name, value in (
            ("target_component", target_component),
            ("source_system", source_system),
            ("source_component", source_component),
        ):
            if not 0 <= value <= 255:
                raise ValueError(f"{name} must be in 0..255, got {value}")
        if autopilot not in ("ardupilot", "px4"):
            raise ValueError(f"autopilot must be 'ardupilot' or 'px4', got {autopilot!r}")
        for name, number in (
            ("setpoint_rate_hz", setpoint_rate_hz),
            ("pose_rate_hz", pose_rate_hz),
            ("link_timeout_s", link_timeout_s),
            ("command_timeout_s", command_timeout_s),
        ):
            if not (math.isfinite(number) and number > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {number}")
        if not (math.isfinite(mode_settle_s) and mode_settle_s >= 0.0):
            raise ValueError(f"mode_settle_s must be >= 0, got {mode_settle_s}")
        if command_retries < 0:
            raise ValueError(f"command_retries must be >= 0, got {command_retries}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(signing_key)}")
        if install_signing and signing_key is None:
            raise ValueError("install_signing needs a signing_key")
        self.vehicle_id = vehicle_id
        self.address = address
        self.target_system = target_system
        self.target_component = target_component
        self.source_system = source_system
        self.source_component = source_component
        self.autopilot: Literal["ardupilot", "px4"] = autopilot
        self.setpoint_rate_hz = float(setpoint_rate_hz)
        self.pose_rate_hz = float(pose_rate_hz)
        self.link_timeout_s = float(link_timeout_s)
        self.command_timeout_s = float(command_timeout_s)
        self.command_retries = int(command_retries)
        self.mode_settle_s = float(mode_settle_s)
        self.install_signing = bool(install_signing)
        self.share_origin = bool(share_origin)
        self._world_origin = world_origin
        self._signing_key = None if signing_key is None else bytes(signing_key)
        self._signing_setup: SigningSetup | None = None
        self._clock = clock
        self._lock = threading.Lock()  # guards _link and _closed (not the link's state)
        self._link: MavlinkLink | None = None
        self._closed = False
        self._streams_requested = False
        self._idle = Telemetry.unconnected(vehicle_id, "UNKNOWN", clock())

    # ---- link lifetime ------------------------------------------------------------

    def connect(self, timeout_s: float) -> None:
        """Open the link, wait for the vehicle's heartbeat, request the telemetry streams.

        Sends a GCS heartbeat at once (so a UDP-server vehicle learns the address), waits
        for a HEARTBEAT from ``target_system``, then asks with SET_MESSAGE_INTERVAL for
        LOCAL_POSITION_NED at ``pose_rate_hz`` (required) and for SYS_STATUS,
        BATTERY_STATUS, EXTENDED_SYS_STATE and EKF_STATUS_REPORT (ArduPilot) or
        ESTIMATOR_STATUS and GLOBAL_POSITION_INT (PX4) at 2 Hz (best effort). Calling it
        again on a live link waits for a heartbeat (and requests the streams if an
        earlier call could not).

        Raises:
            LinkLost: No heartbeat within ``timeout_s`` (the link is closed again, so
                ``connect`` may be retried).
            CommandRejected, CommandTimeout: The pose stream could not be requested (the
                link stays open: telemetry flows, ``connect`` may be called again).
            BridgeError: The connection cannot be opened, or the bridge is closed.
        """
        deadline = self._clock() + timeout_s
        with self._lock:
            if self._closed:
                raise BridgeError(self.vehicle_id, "bridge is closed")
            link = self._link
            fresh = link is None
            if link is None:
                self._streams_requested = False
                link = MavlinkLink(
                    self.vehicle_id,
                    self.address,
                    target_system=self.target_system,
                    target_component=self.target_component,
                    source_system=self.source_system,
                    source_component=self.source_component,
                    autopilot=self.autopilot,
                    setpoint_rate_hz=self.setpoint_rate_hz,
                    command_timeout_s=self.command_timeout_s,
                    command_retries=self.command_retries,
                    signing_key=self._signing_key,
                    clock=self._clock,
                    accept_unsigned=self.install_signing,
                    world_origin=self._world_origin,
                    share_origin=self.share_origin,
                )
                link.start()
                self._link = link
        if not link.wait_for(self._heartbeat_heard, deadline):
            stats = link.snapshot.stats
            if fresh:
                self._drop_link(link)
            raise LinkLost(
                self.vehicle_id,
                f"no HEARTBEAT from system {self.target_system} on {self.address} "
                f"within {timeout_s:g} s{_signature_hint(stats)}",
            )
        if fresh and self.install_signing:
            assert self._signing_key is not None
            budget_s = self.command_timeout_s * (self.command_retries + 1)
            try:
                self.setup_signing(self._signing_key, max(deadline - self._clock(), budget_s))
            except BridgeError:
                self._drop_link(link)
                raise
        if not self._streams_requested:
            self._request_streams(deadline)
            self._streams_requested = True

    def _request_streams(self, deadline: float) -> None:
        budget_s = self.command_timeout_s * (self.command_retries + 1)
        self._request_interval(
            MSG_LOCAL_POSITION_NED, self.pose_rate_hz, max(deadline, self._clock() + budget_s)
        )
        optional = [MSG_SYS_STATUS, MSG_BATTERY_STATUS, MSG_EXTENDED_SYS_STATE, MSG_GPS_RAW_INT]
        if self.autopilot == "ardupilot":
            optional.append(MSG_EKF_STATUS_REPORT)
        else:
            optional += [MSG_ESTIMATOR_STATUS, MSG_GLOBAL_POSITION_INT]
        for message_id in optional:
            try:
                self._request_interval(
                    message_id, STATUS_RATE_HZ, max(deadline, self._clock() + budget_s)
                )
            except CommandRejected:
                continue  # not every autopilot has every message: it stays unknown
            except CommandTimeout:
                return  # it answered the pose request but not this: do not wait per message

    def _drop_link(self, link: MavlinkLink) -> None:
        """Close a link that ``connect`` opened and could not complete."""
        with self._lock:
            if self._link is link:
                self._link = None
        link.stop(CLOSE_JOIN_TIMEOUT_S)

    def close(self) -> None:
        """Stop the I/O thread (joined within 2 s) and close the link. Idempotent."""
        with self._lock:
            self._closed = True
            link, self._link = self._link, None
        if link is not None:
            self._idle = dataclasses.replace(link.snapshot.telemetry, link_ok=False)
            link.stop(CLOSE_JOIN_TIMEOUT_S)

    def __enter__(self) -> MavlinkBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- readiness ------------------------------------------------------------------

    def wait_ready(self, timeout_s: float) -> None:
        """Wait until the vehicle lacks nothing (``Telemetry.not_ready`` is empty) and a
        fresh pose has arrived.

        Nothing lacking means the estimator flags, read in the autopilot's own terms
        (:func:`~bridges.mavlink.codec.estimator_problems`: ArduPilot's
        EKF_STATUS_REPORT, PX4's ESTIMATOR_STATUS; before any such message, SYS_STATUS
        pre-arm checks passing), show a position, and a pose has come; fresh means a
        LOCAL_POSITION_NED younger than ``max(0.5, 3 / pose_rate_hz)`` s. The telemetry
        says what is missing meanwhile (the station reports it while it waits).

        Raises:
            LinkLost: The link is down at the deadline.
            BridgeError: Not ready by the deadline: the reason names everything still
                missing and the raw flags (``EKF flags 0x00a7``).
        """
        link = self._require_link()
        fresh_s = max(0.5, 3.0 / self.pose_rate_hz)

        def ready(snapshot: LinkSnapshot) -> bool:
            t = snapshot.telemetry
            return (
                t.ready
                and not t.not_ready
                and t.pose is not None
                and self._clock() - t.pose.time_s <= fresh_s
            )

        if link.wait_for(ready, self._clock() + timeout_s):
            return
        telemetry = self.telemetry()
        if not telemetry.link_ok:
            raise LinkLost(self.vehicle_id, "link lost while waiting for the estimator")
        flags = link.snapshot.stats.ekf_flags
        missing = list(telemetry.not_ready)
        if telemetry.pose is not None and self._clock() - telemetry.pose.time_s > fresh_s:
            missing.append("pose is stale")
        if not missing:  # became ready just now
            missing.append("not ready at the deadline")
        raw = "" if flags is None else f" (EKF flags 0x{flags:04x})"
        raise BridgeError(
            self.vehicle_id, f"not ready after {timeout_s:.3g} s: {', '.join(missing)}{raw}"
        )

    # ---- commands --------------------------------------------------------------------

    def set_mode(self, mode: FlightMode, timeout_s: float) -> None:
        """Change the flight mode; return once the heartbeat shows it stably.

        ``HOLD`` is ArduCopter BRAKE / PX4 AUTO.LOITER; ``LAND`` is LAND / AUTO.LAND;
        ``GUIDED`` is GUIDED / OFFBOARD (PX4: hover setpoints are streamed first).

        Raises:
            ValueError: For ``FlightMode.OTHER``.
            CommandRejected: Refused, or acknowledged and then reverted.
            CommandTimeout: No ACK, or the heartbeat never showed the mode in time.
        """
        request = mode_request(self.autopilot, mode)
        deadline = self._clock() + timeout_s
        if self.autopilot == "px4" and mode is FlightMode.GUIDED:
            self._prestream_for_offboard(deadline)
        self._command(
            f"set mode {request.name}",
            MAV_CMD_DO_SET_MODE,
            (request.param1, request.param2, request.param3, 0.0, 0.0, 0.0, 0.0),
            deadline,
            VerifyMode(request, self.mode_settle_s),
        )

    def arm(self, timeout_s: float) -> None:
        """Arm the motors; return once the heartbeat shows them armed.

        Raises:
            CommandRejected: Arming refused (e.g. estimator not ready, wrong mode).
            CommandTimeout: No ACK, or never reported armed in time.
        """
        self._command(
            "arm",
            MAV_CMD_COMPONENT_ARM_DISARM,
            (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            self._clock() + timeout_s,
            VerifyArmed(True),
        )

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        """Climb to ``altitude_m`` above home (returns on the ACK).

        ArduCopter takes the height above home in param7 (in GUIDED, armed). PX4 takes
        an altitude above mean sea level: the bridge adds its home's altitude
        (GLOBAL_POSITION_INT ``alt - relative_alt``), from a message that came after the
        vehicle armed, since PX4 sets its home again at arming (measured on v1.16 SITL:
        0.2-0.4 m off the EKF origin). PX4 then flies AUTO.TAKEOFF and ends in
        AUTO.LOITER, no longer in OFFBOARD: ``Telemetry.taking_off`` shows the climb.

        Raises:
            ValueError: If ``altitude_m`` is not positive and finite.
            BridgeError: PX4 without a home altitude (no GLOBAL_POSITION_INT yet).
            CommandTimeout: PX4 armed, and no GLOBAL_POSITION_INT since within the timeout.
            CommandRejected, CommandTimeout: As for every command.
        """
        if not (math.isfinite(altitude_m) and altitude_m > 0.0):
            raise ValueError(f"altitude_m must be positive and finite, got {altitude_m}")
        deadline = self._clock() + timeout_s
        if self.autopilot == "ardupilot":
            params = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(altitude_m))
        else:
            home = self._px4_home_altitude(deadline)
            nan = math.nan  # NaN: "current" for PX4's yaw, latitude and longitude
            params = (nan, 0.0, 0.0, nan, nan, nan, home + float(altitude_m))
        self._command(f"takeoff to {altitude_m:g} m", MAV_CMD_NAV_TAKEOFF, params, deadline)

    def _px4_home_altitude(self, deadline: float) -> float:
        """PX4's home altitude (AMSL, m), from after its arming if it is armed."""
        link = self._require_link()
        stats = link.snapshot.stats
        if stats.home_altitude_amsl_m is None:
            raise BridgeError(
                self.vehicle_id, "PX4 takeoff needs the home altitude (no GLOBAL_POSITION_INT yet)"
            )

        def fresh(snapshot: LinkSnapshot) -> bool:
            s = snapshot.stats
            return s.armed_since_s is None or (
                s.home_altitude_time_s is not None and s.home_altitude_time_s > s.armed_since_s
            )

        if not link.wait_for(fresh, deadline):
            raise CommandTimeout(
                self.vehicle_id,
                "PX4 takeoff: no GLOBAL_POSITION_INT since arming (PX4 sets its home at arming)",
            )
        home = link.snapshot.stats.home_altitude_amsl_m
        assert home is not None
        return home

    def land(self, timeout_s: float) -> None:
        """Switch to LAND (and stop the setpoint stream, whatever the answer).

        Raises:
            CommandRejected, CommandTimeout: As for :meth:`set_mode`.
        """
        try:
            self.set_mode(FlightMode.LAND, timeout_s)
        finally:
            self._stop_stream_if_linked()

    def kill(self, timeout_s: float) -> None:
        """Stop the motors now, in flight too: a forced disarm (400, p1 = 0, p2 = 21196).

        Stops the setpoint stream too.

        Raises:
            CommandRejected, CommandTimeout: As for every command.
        """
        try:
            self._command(
                "kill (forced disarm)",
                MAV_CMD_COMPONENT_ARM_DISARM,
                (0.0, FORCE_DISARM_MAGIC, 0.0, 0.0, 0.0, 0.0, 0.0),
                self._clock() + timeout_s,
                VerifyArmed(False),
            )
        finally:
            self._stop_stream_if_linked()

    # ---- streaming ---------------------------------------------------------------

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Make ``setpoint`` the one streamed from now on (starts the stream).

        Sent as SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED, converted to NED.

        Raises:
            ValueError: If any number in it is not finite (or beyond float32): such a
                setpoint never reaches the wire.
            BridgeError: Not connected.
        """
        codec.setpoint_to_wire(setpoint)  # raises before anything is queued
        self._require_link().post(StreamSetpoint(setpoint))

    def stop_setpoints(self) -> None:
        """Stop streaming setpoints.

        Raises:
            BridgeError: Not connected.
        """
        self._require_link().post(StopStream())

    def forward_pose(self, pose: Pose) -> None:
        """Send an external pose to the autopilot as VISION_POSITION_ESTIMATE.

        NED position; roll and pitch 0; yaw from ``pose.yaw_enu_rad`` (0 if None);
        ``usec`` is the pose's station time.

        Raises:
            ValueError: Non-finite position, time or yaw.
            BridgeError: Not connected.
        """
        codec.vision_fields(pose)
        self._require_link().post(ForwardPose(pose))

    def use_world_frame(self, origin: GeodeticPoint) -> None:
        """Report poses in the world ENU frame about ``origin`` from now on.

        Safe from any thread, before or after :meth:`connect`; calling it again with the
        same origin changes nothing. A different origin drops the current pose (it was in
        the old world frame) until the next LOCAL_POSITION_NED.
        """
        with self._lock:
            self._world_origin = origin
            link = self._link
        if link is not None and link.alive:
            link.post(UseWorldFrame(origin))

    def set_global_origin(
        self, latitude_deg: float, longitude_deg: float, altitude_m: float
    ) -> None:
        """Send SET_GPS_GLOBAL_ORIGIN once (for vehicles without GPS; no ACK exists).

        Args:
            latitude_deg: WGS-84 latitude of the local origin (deg).
            longitude_deg: WGS-84 longitude (deg).
            altitude_m: Altitude above mean sea level (m).

        Raises:
            ValueError: Out-of-range or non-finite values.
            BridgeError: Not connected.
        """
        if not (math.isfinite(latitude_deg) and -90.0 <= latitude_deg <= 90.0):
            raise ValueError(f"latitude_deg must be in [-90, 90], got {latitude_deg}")
        if not (math.isfinite(longitude_deg) and -180.0 <= longitude_deg <= 180.0):
            raise ValueError(f"longitude_deg must be in [-180, 180], got {longitude_deg}")
        if not (math.isfinite(altitude_m) and abs(altitude_m) < 2.0e6):
            raise ValueError(f"altitude_m must be finite and plausible, got {altitude_m}")
        self._require_link().post(
            SendOrigin(
                round(latitude_deg * 1e7), round(longitude_deg * 1e7), round(altitude_m * 1000)
            )
        )

    # ---- parameters and signing -----------------------------------------------------

    def read_parameters(self, names: Sequence[str], timeout_s: float) -> dict[str, float]:
        """Read autopilot parameters by name (PARAM_REQUEST_READ / PARAM_VALUE).

        Each name is requested with ``param_index = -1`` and resent every
        ``command_timeout_s`` (at most ``command_retries`` times) until its PARAM_VALUE
        arrives; a few are outstanding at a time. Values are decoded as the autopilot
        encodes them (ArduPilot: float cast; PX4: integers bytewise), so an integer
        parameter comes back as an integral float.

        Args:
            names: Parameter names, 1-16 of ``A-Z a-z 0-9 _`` (duplicates are read once).
            timeout_s: Longest time to wait for all of them (s).

        Returns:
            Name -> value of every parameter read. A parameter the autopilot does not
            have is simply missing (neither stack answers an unknown name).

        Raises:
            ValueError: A malformed name, or a non-positive timeout.
            BridgeError: Not connected, or the link failed meanwhile.
        """
        wanted = tuple(dict.fromkeys(names))
        for name in wanted:
            params.param_id_to_wire(name)  # raises ValueError
        if not (math.isfinite(timeout_s) and timeout_s > 0.0):
            raise ValueError(f"timeout_s must be positive and finite, got {timeout_s}")
        if not wanted:
            return {}
        request = ReadParameters(wanted, deadline_s=self._clock() + timeout_s)
        return self._require_link().ask(request, "read parameters")

    def setup_signing(self, key: bytes, timeout_s: float) -> SigningSetup:
        """Install a MAVLink 2 signing key on the vehicle, then sign with it.

        Sends SETUP_SIGNING (key and a wall-clock initial timestamp; resent every
        ``command_timeout_s``, at most ``command_retries`` times). It has no answer: the
        key counts as installed when a message from the vehicle arrives signed with it.
        From then on the bridge signs everything and drops whatever is not signed with
        the key, and later connects use it. Then one unsigned, harmless command
        (REQUEST_AUTOPILOT_CAPABILITIES, which nothing else here sends) tells whether
        this link still obeys unsigned traffic (it waits :data:`UNSIGNED_PROBE_S` more).

        The key travels in clear: install it only over a link you trust. ArduPilot
        refuses SETUP_SIGNING while armed, and over any link but its first MAVLink
        channel (SERIAL0, USB) it takes a new key only signed with the old one.

        Args:
            key: The 32-byte key.
            timeout_s: Longest wait for the vehicle to sign with it (s).

        Returns:
            What the installation showed.

        Raises:
            ValueError: A key that is not 32 bytes, or a non-positive timeout.
            CommandRejected: The vehicle is armed.
            CommandTimeout: No message signed with the key after the last resend or by
                ``timeout_s`` (the reason says whether it kept sending unsigned or signed
                with another key).
            BridgeError: Not connected.
        """
        if len(key) != 32:
            raise ValueError(f"key must be 32 bytes, got {len(key)}")
        if not (math.isfinite(timeout_s) and timeout_s > 0.0):
            raise ValueError(f"timeout_s must be positive and finite, got {timeout_s}")
        request = InstallSigning(bytes(key), deadline_s=self._clock() + timeout_s)
        confirmed_after_s, sends = self._require_link().ask(request, "signing")
        with self._lock:
            self._signing_key = bytes(key)
        setup = SigningSetup(confirmed_after_s, sends, self._obeys_unsigned())
        self._signing_setup = setup
        return setup

    @property
    def signing_setup(self) -> SigningSetup | None:
        """What the last key installation on this bridge showed (None: none yet)."""
        return self._signing_setup

    def _obeys_unsigned(self) -> bool:
        """Whether the vehicle answers an unsigned command on this link."""
        try:
            self._command(
                "unsigned probe (REQUEST_AUTOPILOT_CAPABILITIES)",
                MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                self._clock() + UNSIGNED_PROBE_S,
                unsigned=True,
            )
        except CommandTimeout:
            return False
        except CommandRejected:
            return True  # refused, but answered: it read the unsigned command
        return True

    # ---- snapshots ---------------------------------------------------------------

    def telemetry(self) -> Telemetry:
        """The latest snapshot (never blocks).

        ``link_ok`` and ``time_s`` are evaluated now, on the published snapshot: the link
        is ok while the I/O thread runs and the last message from the autopilot
        (heartbeat or any other) is younger than ``link_timeout_s``.
        """
        link = self._link
        if link is None:
            return self._idle
        snapshot = link.snapshot
        return dataclasses.replace(
            snapshot.telemetry, link_ok=self._link_ok(snapshot), time_s=self._clock()
        )

    def stats(self) -> MavlinkStats:
        """Counters of the link (rejected messages, parse errors, retries, ...)."""
        link = self._link
        return MavlinkStats() if link is None else link.snapshot.stats

    # ---- internals -----------------------------------------------------------------

    def _link_ok(self, snapshot: LinkSnapshot) -> bool:
        last = snapshot.telemetry.last_heartbeat_s
        return snapshot.alive and last is not None and self._clock() - last < self.link_timeout_s

    def _heartbeat_heard(self, snapshot: LinkSnapshot) -> bool:
        return snapshot.stats.heartbeats_received > 0 and self._link_ok(snapshot)

    def _require_link(self) -> MavlinkLink:
        link = self._link
        if link is None:
            reason = "bridge is closed" if self._closed else "not connected"
            raise BridgeError(self.vehicle_id, reason)
        return link

    def _stop_stream_if_linked(self) -> None:
        link = self._link
        if link is not None and link.alive:
            link.post(StopStream())

    def _request_interval(self, message_id: int, rate_hz: float, deadline: float) -> None:
        self._command(
            f"SET_MESSAGE_INTERVAL {message_id} at {rate_hz:g} Hz",
            MAV_CMD_SET_MESSAGE_INTERVAL,
            (float(message_id), 1e6 / rate_hz, 0.0, 0.0, 0.0, 0.0, 0.0),
            deadline,
        )

    def _prestream_for_offboard(self, deadline: float) -> None:
        # PX4 accepts OFFBOARD only after > 2 Hz setpoints for about a second.
        link = self._require_link()
        if link.snapshot.stats.streaming_since_s is None:
            link.post(StreamSetpoint(Setpoint.hover()))

        def streamed_long_enough(snapshot: LinkSnapshot) -> bool:
            since = snapshot.stats.streaming_since_s
            return since is not None and snapshot.stats.time_s - since >= PX4_OFFBOARD_PRESTREAM_S

        if not link.wait_for(streamed_long_enough, deadline):
            raise CommandTimeout(
                self.vehicle_id, "set mode OFFBOARD: no time left to pre-stream setpoints"
            )

    def _command(
        self,
        label: str,
        command: int,
        params: tuple[float, float, float, float, float, float, float],
        deadline: float,
        verify: VerifyMode | VerifyArmed | None = None,
        *,
        unsigned: bool = False,
    ) -> None:
        request = CommandRequest(label, command, params, verify, unsigned, deadline_s=deadline)
        self._require_link().ask(request, label)


def _signature_hint(stats: MavlinkStats) -> str:
    """Why a signing link heard no heartbeat, from what it dropped (or "")."""
    if stats.signature_errors == 0:
        return ""
    wrong = min(stats.wrongly_signed, stats.signature_errors)
    unsigned = stats.signature_errors - wrong
    if wrong:
        return f"; {wrong} messages were signed with another key: the vehicle holds a different key"
    return (
        f"; {unsigned} unsigned messages were dropped: the vehicle does not sign (no key "
        "installed? [signing] install = true installs it over a trusted link)"
    )


if TYPE_CHECKING:  # mypy checks that the class implements the protocol
    _conforms: VehicleBridge = MavlinkBridge("", "", target_system=1)

__all__ = ["UNSIGNED_PROBE_S", "MavlinkBridge", "MavlinkStats", "build_bridge"]


def build_bridge(settings: BridgeSettings) -> MavlinkBridge:
    """The bridge of a mission's MAVLink vehicle (the registry's builder, ``bridges.kinds``)."""
    return MavlinkBridge(
        settings.vehicle_id,
        settings.address,
        target_system=settings.sysid,
        autopilot=cast(Literal["ardupilot", "px4"], settings.autopilot),
        setpoint_rate_hz=settings.setpoint_rate_hz,
        pose_rate_hz=30.0,  # 3 poses a control period; 50 Hz measured slower (GIL)
        link_timeout_s=settings.link_timeout_s,
        signing_key=settings.signing_key,
        install_signing=settings.install_signing,
        clock=settings.clock,
        world_origin=settings.world_origin,
        share_origin=settings.share_origin,
    )
