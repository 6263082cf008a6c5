"""`CrazyflieBridge`: one Crazyflie behind the :class:`VehicleBridge` protocol, over cflib.

The bridge is the caller-side half: it validates arguments, turns each method into a
request for the vehicle's I/O thread (:class:`~bridges.crazyflie.link.CrazyflieLink`,
the only user of the cflib ``Crazyflie`` object) and waits for the answer with a
deadline. Every cflib exception is translated into a :class:`BridgeError` (the cflib
exception is its ``__cause__``).

A Crazyflie has no flight modes; the bridge keeps its own:

* ``GUIDED``: setpoints handed to :meth:`send_setpoint` are streamed (low-level
  commander, which has priority over the high-level one). Setpoints outside GUIDED are
  dropped and counted (``stats().setpoints_ignored_mode``), as ArduCopter drops them.
* ``HOLD``: the stream stops (notify-setpoint-stop) and the high-level commander brakes
  into a hover where the vehicle is (``go_to``).
* ``LAND``: the high-level commander lands on the ground the vehicle took off from; once
  down, the I/O thread sends a high-level stop and disarms (so ``landed and not armed``
  follows, as with ArduCopter).
* ``OTHER``: after connecting, before any mode was set.

Confirmation: commands are confirmed by the supervisor bitfield (log
``supervisor.info``) received after the send: ``arm`` by *armed*, ``takeoff`` /
``HOLD`` / ``land`` by *high-level control active*, ``kill`` by *locked* or not armed;
``GUIDED`` needs nothing from the vehicle. Unconfirmed commands are resent every
``command_timeout_s`` (at most ``command_retries`` times) until ``timeout_s``.

Watchdogs (the vehicle must stop on its own when the station is gone):

* While streaming, the firmware's commander watchdog levels the vehicle 0.5 s after the
  last setpoint and stops the motors after 2 s. Leaving the stream always goes through
  ``send_notify_setpoint_stop`` and a high-level command, never silence.
* Under the high-level commander (takeoff, hover, landing) that watchdog does not run, so
  with ``estop_watchdog`` (default) the bridge sends the supervisor's emergency-stop
  watchdog at 4 Hz from the first ``arm`` on: 1 s after the last one the firmware stops
  the motors and locks. A vehicle whose link is lost therefore stops within about 1 s
  in any mode, and one whose bridge was closed locks itself 1 s later and must be
  rebooted before it flies again.
* ``close()`` closes the cflib link, and cflib sends a zero-thrust setpoint first: the
  motors stop. Land before closing.

Radio bandwidth (per vehicle, defaults): up 20 setpoints + at most 30 external poses +
4 emergency-stop watchdogs + 10 pings (cflib's latency probe) = 64 packets/s; down
20 state + 10 status log packets + 10 ping answers = 40 packets/s, carried in the radio's
acknowledgements. One ``Crazyflie`` object, cflib link and I/O thread per vehicle;
several links on one Crazyradio share its packet rate (cflib serialises them), so fewer
vehicles per radio, a lower ``extpos_rate_hz`` or more radios keep each within budget.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from bridges.base import (
    BridgeError,
    FlightMode,
    LinkLost,
    Pose,
    Setpoint,
    Telemetry,
    VehicleBridge,
)
from bridges.crazyflie import codec
from bridges.crazyflie.link import (
    CommandRequest,
    CrazyflieLink,
    CrazyflieSnapshot,
    CrazyflieStats,
)
from bridges.iothread import ForwardPose, StopStream, StreamSetpoint
from bridges.kinds import BridgeSettings

CLOSE_JOIN_TIMEOUT_S = 3.0
_DRIVERS_LOCK = threading.Lock()


def init_cflib_drivers() -> None:
    """Initialise cflib's link drivers once per process (cflib keeps them globally)."""
    import cflib.crtp

    with _DRIVERS_LOCK:
        if not cflib.crtp.CLASSES:
            cflib.crtp.init_drivers()


def default_crazyflie_factory(toc_cache_dir: str | None) -> Callable[[], Any]:
    """A factory of cflib ``Crazyflie`` objects (drivers initialised on first use).

    Args:
        toc_cache_dir: Directory where cflib caches TOCs by CRC (faster reconnects), or
            None for no cache.
    """

    def build() -> Any:
        from cflib.crazyflie import Crazyflie

        init_cflib_drivers()
        return Crazyflie(rw_cache=toc_cache_dir)

    return build


class CrazyflieBridge:
    """One Crazyflie as the station sees it. Every method is safe to call from any thread.

    Args:
        vehicle_id: The mission's name of the vehicle.
        uri: cflib link URI: ``radio://0/80/2M/E7E7E7E701`` (Crazyradio),
            ``udp://127.0.0.1:19850`` (a simulator: cflib's UDP driver sends one CRTP
            packet per datagram to that address), ``usb://0``, ``tcp://...``.
        clock: Station monotonic clock (s); every time in telemetry is on it.
        setpoint_rate_hz: Re-send rate of the streamed setpoint (Hz, >= 20 keeps the
            firmware's 0.5 s watchdog far away).
        link_timeout_s: ``link_ok`` is false when the last packet of the vehicle (log
            data or a ping answer) is older than this (s).
        command_timeout_s: Resend an unconfirmed command after this long (s).
        command_retries: Resends of an unconfirmed command.
        extpos_rate_hz: Highest rate at which :meth:`forward_pose` reaches the
            estimator (newer poses replace older ones in between).
        send_orientation: Forward the yaw too (``send_extpose``) when a pose has one.
        estop_watchdog: Send the supervisor's emergency-stop watchdog from the first
            ``arm`` on (see the module docstring).
        frame_offset_m: The Crazyflie's origin in the station's world frame:
            ``world = crazyflie + offset`` (m).
        state_period_ms: Period of the ``stateEstimate`` log block (10..2540 ms).
        status_period_ms: Period of the supervisor/battery log block (10..2540 ms).
        takeoff_speed_mps: Mean climb speed of a takeoff (its duration is
            ``max(1 s, altitude / speed)``).
        land_speed_mps: Mean descent speed of a landing.
        max_yaw_rate_dps: Clamp of the yaw-rate command toward a setpoint's yaw.
        params: Parameters to set once connected (complete name -> value), e.g.
            ``{"stabilizer.estimator": 2}``. ``commander.enHighLevel`` is set to 1
            unless given.
        toc_cache_dir: Directory for cflib's TOC cache, or None.
        crazyflie_factory: Builds the cflib ``Crazyflie`` (tests inject a fake);
            default: :func:`default_crazyflie_factory`.

    Attributes:
        vehicle_id: The mission's name of the vehicle; ``uri`` and the other arguments
            are kept under their own names.

    Raises:
        ValueError: If an argument is out of range.
    """

    def __init__(
        self,
        vehicle_id: str,
        uri: str,
        *,
        clock: Callable[[], float] = time.monotonic,
        setpoint_rate_hz: float = 20.0,
        link_timeout_s: float = 0.5,
        command_timeout_s: float = 0.5,
        command_retries: int = 3,
        extpos_rate_hz: float = 30.0,
        send_orientation: bool = False,
        estop_watchdog: bool = True,
        frame_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
        state_period_ms: int = 50,
        status_period_ms: int = 100,
        takeoff_speed_mps: float = 0.5,
        land_speed_mps: float = 0.3,
        max_yaw_rate_dps: float = 90.0,
        params: Mapping[str, float] | None = None,
        toc_cache_dir: str | None = None,
        crazyflie_factory: Callable[[], Any] | None = None,
    ) -> None:
        for name, number in (
            ("setpoint_rate_hz", setpoint_rate_hz),
            ("link_timeout_s", link_timeout_s),
            ("command_timeout_s", command_timeout_s),
            ("extpos_rate_hz", extpos_rate_hz),
            ("takeoff_speed_mps", takeoff_speed_mps),
            ("land_speed_mps", land_speed_mps),
            ("max_yaw_rate_dps", max_yaw_rate_dps),
        ):
            if not (math.isfinite(number) and number > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {number}")
        if setpoint_rate_hz < 2.5:
            raise ValueError("setpoint_rate_hz below 2.5 Hz trips the firmware's 0.5 s watchdog")
        for name, period in (
            ("state_period_ms", state_period_ms),
            ("status_period_ms", status_period_ms),
        ):
            if isinstance(period, bool) or not isinstance(period, int) or not 10 <= period <= 2540:
                raise ValueError(f"{name} must be an integer in [10, 2540] ms, got {period!r}")
        if command_retries < 0:
            raise ValueError(f"command_retries must be >= 0, got {command_retries}")
        checked: dict[str, float] = {}
        for key, value in (params or {}).items():
            if not isinstance(key, str) or key.count(".") != 1 or not math.isfinite(value):
                raise ValueError(f"params: {key!r} = {value!r} is not 'group.name' = number")
            checked[key] = float(value)
        self.vehicle_id = vehicle_id
        self.uri = uri
        self.setpoint_rate_hz = float(setpoint_rate_hz)
        self.link_timeout_s = float(link_timeout_s)
        self.command_timeout_s = float(command_timeout_s)
        self.command_retries = int(command_retries)
        self.extpos_rate_hz = float(extpos_rate_hz)
        self.send_orientation = bool(send_orientation)
        self.estop_watchdog = bool(estop_watchdog)
        self.frame_offset_m = codec.frame_offset(frame_offset_m)
        self.state_period_ms = state_period_ms
        self.status_period_ms = status_period_ms
        self.takeoff_speed_mps = float(takeoff_speed_mps)
        self.land_speed_mps = float(land_speed_mps)
        self.max_yaw_rate_dps = float(max_yaw_rate_dps)
        self.params: Mapping[str, float] = checked
        self._factory = crazyflie_factory or default_crazyflie_factory(toc_cache_dir)
        self._clock = clock
        self._lock = threading.Lock()  # guards _link and _closed (not the link's state)
        self._link: CrazyflieLink | None = None
        self._closed = False
        self._idle = Telemetry.unconnected(vehicle_id, "IDLE", clock())
        self._idle_stats = CrazyflieStats(phase="closed")

    # ---- link lifetime ------------------------------------------------------------

    def connect(self, timeout_s: float) -> None:
        """Open the cflib link, download TOCs and parameters, start the log blocks.

        Returns once the first packet of both log blocks has arrived (pose, supervisor
        state and battery are known). Calling it again on a live link
        only waits for that; on a failed or lost link it opens a new one.

        Raises:
            LinkLost: The vehicle did not answer, the connection failed or was lost
                (the link is closed again, so ``connect`` may be retried).
            BridgeError: The log blocks or parameters could not be set up (e.g. a
                firmware without ``supervisor.info``), or the bridge is closed.
        """
        deadline = self._clock() + timeout_s
        with self._lock:
            if self._closed:
                raise BridgeError(self.vehicle_id, "bridge is closed")
            link = self._link
            if link is not None and (
                not link.alive or link.snapshot.stats.phase in ("failed", "lost", "closed")
            ):
                link.stop(CLOSE_JOIN_TIMEOUT_S)
                link = None
            fresh = link is None
            if link is None:
                link = CrazyflieLink(
                    self.vehicle_id,
                    self.uri,
                    crazyflie_factory=self._factory,
                    clock=self._clock,
                    setpoint_rate_hz=self.setpoint_rate_hz,
                    extpos_rate_hz=self.extpos_rate_hz,
                    send_orientation=self.send_orientation,
                    estop_watchdog=self.estop_watchdog,
                    frame_offset_m=self.frame_offset_m,
                    state_period_ms=self.state_period_ms,
                    status_period_ms=self.status_period_ms,
                    command_timeout_s=self.command_timeout_s,
                    command_retries=self.command_retries,
                    takeoff_speed_mps=self.takeoff_speed_mps,
                    land_speed_mps=self.land_speed_mps,
                    max_yaw_rate_dps=self.max_yaw_rate_dps,
                    params=self.params,
                )
                link.start()
            self._link = link

        def settled(snapshot: CrazyflieSnapshot) -> bool:
            return snapshot.stats.phase in ("connected", "failed", "lost") or not snapshot.alive

        link.wait_for(settled, deadline)
        stats = link.snapshot.stats
        if stats.phase == "connected":
            return
        if fresh or stats.phase in ("failed", "lost"):
            with self._lock:
                if self._link is link:
                    self._link = None
            self._idle_stats = link.snapshot.stats
            link.stop(CLOSE_JOIN_TIMEOUT_S)
        cause = link.failure_cause
        if stats.phase == "failed" and stats.error and stats.error.startswith("setup failed"):
            raise BridgeError(self.vehicle_id, f"{self.uri}: {stats.error}") from cause
        if stats.phase in ("failed", "lost"):
            raise LinkLost(self.vehicle_id, f"{self.uri}: {stats.error}") from cause
        raise LinkLost(
            self.vehicle_id,
            f"{self.uri}: not connected within {timeout_s:g} s (stuck in {stats.phase!r})",
        )

    def close(self) -> None:
        """Stop the I/O thread and close the cflib link (its zero-thrust setpoint stops
        the motors). Idempotent."""
        with self._lock:
            self._closed = True
            link, self._link = self._link, None
        if link is not None:
            link.stop(CLOSE_JOIN_TIMEOUT_S)
            self._idle = dataclasses.replace(link.snapshot.telemetry, link_ok=False)
            self._idle_stats = link.snapshot.stats

    def __enter__(self) -> CrazyflieBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- readiness ------------------------------------------------------------------

    def wait_ready(self, timeout_s: float) -> None:
        """Wait until the supervisor can arm (or is armed) and a fresh estimate is in.

        Fresh: a state log packet younger than ``max(0.5 s, 3 state periods)``.

        Raises:
            LinkLost: The link is down at the deadline.
            BridgeError: Not ready by the deadline (the reason says what is missing).
        """
        link = self._require_link()
        fresh_s = max(0.5, 3e-3 * self.state_period_ms)

        def ready(snapshot: CrazyflieSnapshot) -> bool:
            t = snapshot.telemetry
            return t.ready and t.pose is not None and self._clock() - t.pose.time_s <= fresh_s

        if link.wait_for(ready, self._clock() + timeout_s):
            return
        telemetry = self.telemetry()
        if not telemetry.link_ok:
            raise LinkLost(self.vehicle_id, "link lost while waiting for the estimator")
        bits = link.snapshot.stats.supervisor_bits
        missing = []
        if not telemetry.ready:
            state = "unknown" if bits is None else codec.SupervisorState(bits).describe()
            missing.append(f"supervisor not ready ({state})")
        if telemetry.pose is None:
            missing.append("no state estimate")
        elif self._clock() - telemetry.pose.time_s > fresh_s:
            missing.append("state estimate is stale")
        raise BridgeError(self.vehicle_id, f"not ready after {timeout_s:g} s: {', '.join(missing)}")

    # ---- commands --------------------------------------------------------------------

    def set_mode(self, mode: FlightMode, timeout_s: float) -> None:
        """Switch the bridge's mode (see the module docstring for what each one does).

        Raises:
            ValueError: For ``FlightMode.OTHER``.
            CommandRejected: Locked or crashed (GUIDED, HOLD), or the vehicle disarmed.
            CommandTimeout: HOLD / LAND not confirmed in time.
            LinkLost, BridgeError: Link down or not connected.
        """
        if mode is FlightMode.GUIDED:
            self._command("guided", timeout_s)
        elif mode is FlightMode.HOLD:
            self._command("hold", timeout_s)
        elif mode is FlightMode.LAND:
            self.land(timeout_s)
        else:
            raise ValueError(f"cannot switch a Crazyflie to {mode}")

    def arm(self, timeout_s: float) -> None:
        """Arm through the supervisor; return once ``supervisor.info`` shows armed.

        Also starts the emergency-stop watchdog (``estop_watchdog``).

        Raises:
            CommandRejected: Locked, or the supervisor cannot arm (pre-flight checks).
            CommandTimeout: Never reported armed in time.
        """
        self._command("arm", timeout_s)

    def disarm(self, timeout_s: float) -> None:
        """Disarm through the supervisor (stops the motors, in flight too).

        Raises:
            CommandTimeout: Never reported disarmed in time.
        """
        self._command("disarm", timeout_s)

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        """High-level takeoff to ``altitude_m`` above the current estimate's height.

        Returns once the supervisor shows high-level control active.

        Raises:
            ValueError: If ``altitude_m`` is not positive and finite.
            CommandRejected: Not armed, already flying, locked, no estimate.
            CommandTimeout: Not confirmed in time.
        """
        if not (math.isfinite(altitude_m) and altitude_m > 0.0):
            raise ValueError(f"altitude_m must be positive and finite, got {altitude_m}")
        self._command("takeoff", timeout_s, height_m=float(altitude_m))

    def land(self, timeout_s: float) -> None:
        """High-level land on the take-off ground (stops the stream first).

        Returns once the landing has started (high-level control active), or at once if
        the vehicle is not flying; once down the bridge stops the motors and disarms.

        Raises:
            CommandRejected: Locked.
            CommandTimeout: Not confirmed in time.
        """
        self._command("land", timeout_s)

    def kill(self, timeout_s: float) -> None:
        """Emergency stop through the supervisor: motors off now, in flight too.

        The firmware locks afterwards (a reboot is needed to fly again). Returns once
        ``supervisor.info`` shows locked or disarmed.

        Raises:
            CommandTimeout: Not confirmed in time.
        """
        self._command("kill", timeout_s)

    # ---- streaming ---------------------------------------------------------------

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Make ``setpoint`` the one streamed from now on (in GUIDED; dropped otherwise).

        ``VELOCITY`` goes out as ``send_velocity_world_setpoint``, the other kinds as
        ``send_full_state_setpoint`` (see :func:`bridges.crazyflie.codec.setpoint_to_wire`).

        Raises:
            ValueError: Non-finite or unencodable values (never reach the wire).
            BridgeError: Not connected.
        """
        codec.check_setpoint(setpoint)
        self._require_link().post(StreamSetpoint(setpoint))

    def stop_setpoints(self) -> None:
        """Stop streaming; a flying vehicle is handed to the high-level commander, which
        brakes it into a hover (never silence: that would trip the 2 s motor cut).

        Raises:
            BridgeError: Not connected.
        """
        self._require_link().post(StopStream())

    def forward_pose(self, pose: Pose) -> None:
        """Feed an external (mocap) world pose to the estimator (``extpos``).

        At most ``extpos_rate_hz``; between sends the newest pose replaces older ones.

        Raises:
            ValueError: Non-finite position, time or yaw.
            BridgeError: Not connected.
        """
        if not (np.all(np.isfinite(pose.position_enu_m)) and math.isfinite(pose.time_s)):
            raise ValueError(f"pose is not finite: {pose.position_enu_m} at {pose.time_s}")
        if pose.yaw_enu_rad is not None and not math.isfinite(pose.yaw_enu_rad):
            raise ValueError(f"pose yaw is not finite: {pose.yaw_enu_rad}")
        self._require_link().post(ForwardPose(pose))

    # ---- snapshots ---------------------------------------------------------------

    def telemetry(self) -> Telemetry:
        """The latest snapshot (never blocks).

        ``link_ok`` and ``time_s`` are evaluated now: the link is ok while the I/O
        thread runs, cflib has not reported it lost, and the last packet of the vehicle
        is younger than ``link_timeout_s``.
        """
        link = self._link
        if link is None:
            return self._idle
        snapshot = link.snapshot
        return dataclasses.replace(
            snapshot.telemetry, link_ok=self._link_ok(snapshot), time_s=self._clock()
        )

    def stats(self) -> CrazyflieStats:
        """Counters and internals of the link (phase, latency, packets, ...)."""
        link = self._link
        return self._idle_stats if link is None else link.snapshot.stats

    # ---- internals -----------------------------------------------------------------

    def _link_ok(self, snapshot: CrazyflieSnapshot) -> bool:
        last = snapshot.last_rx_s
        return (
            snapshot.alive
            and snapshot.stats.phase == "connected"
            and last is not None
            and self._clock() - last < self.link_timeout_s
        )

    def _require_link(self) -> CrazyflieLink:
        link = self._link
        if link is None:
            reason = "bridge is closed" if self._closed else "not connected"
            raise BridgeError(self.vehicle_id, reason)
        return link

    def _command(self, action: str, timeout_s: float, *, height_m: float = 0.0) -> None:
        link = self._require_link()
        link.ask(CommandRequest(action, height_m, deadline_s=self._clock() + timeout_s), action)


if TYPE_CHECKING:  # mypy checks that the class implements the protocol
    _conforms: VehicleBridge = CrazyflieBridge("", "")

__all__ = ["CrazyflieBridge", "build_bridge", "default_crazyflie_factory", "init_cflib_drivers"]


def build_bridge(settings: BridgeSettings) -> CrazyflieBridge:
    """The bridge of a mission's Crazyflie (the registry's builder, ``bridges.kinds``)."""
    return CrazyflieBridge(
        settings.vehicle_id,
        settings.address,
        clock=settings.clock,
        setpoint_rate_hz=settings.setpoint_rate_hz,
    )
