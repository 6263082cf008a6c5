"""`MocapSource`: one thread turning a mocap stream into per-vehicle world poses.

The thread owns a :class:`~bridges.mocap.readers.FrameReader` and a
:class:`~bridges.mocap.tracker.MocapTracker`. It reads a frame (waiting at most
``check_period_s``), lets the tracker process it, evaluates the monitors, and publishes
one immutable :class:`MocapSnapshot` by a single reference swap. Readers of poses never
lock and never block.

Warnings (rate, latency, dropout transitions) are logged and handed to ``on_warning``;
``on_publish`` gets every snapshot made after a frame. Both callbacks run on the mocap
thread and must return quickly (post to a queue; "messages up").

For the pose-loss interlock, :meth:`MocapSource.dropped_out` and
:meth:`MocapSource.fresh_pose` evaluate a body's age *now*, from the time of its last
accepted sample, so they stay right even if the mocap thread stalls.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

from bridges.base import Pose
from bridges.mocap.config import MocapConfig
from bridges.mocap.readers import FrameReader, MotionCaptureReader, SimStreamReader
from bridges.mocap.tracker import MocapTracker
from bridges.mocap.types import BodyStatus, MocapCounts, MocapError, MocapWarning

_log = logging.getLogger(__name__)

RECENT_WARNINGS = 64
CLOSE_JOIN_TIMEOUT_S = 2.0


@dataclass(frozen=True, slots=True)
class MocapSnapshot:
    """What the mocap thread publishes (swapped as one reference).

    Attributes:
        poses: Vehicle id -> latest accepted world pose (check its age or ``bodies``).
        bodies: Vehicle id -> body status, evaluated at ``time_s``.
        counts: Counters.
        rate_hz: Frames per second over the window (None during the first window).
        latency_median_s: Median capture-to-receive latency over the window, or None.
        latency_max_s: Largest latency over the window, or None.
        active_warnings: (kind, subject) of every warning currently raised.
        recent_warnings: The last warnings (raised and cleared), oldest first.
        frame_number: Number of the last processed frame, or None.
        frame_capture_time_s: Capture time of the last processed frame (station clock),
            or None if unknown.
        frame_receive_time_s: Receive time of the last processed frame, or None.
        running: Whether the mocap thread runs.
        error: Why it stopped or failed, or None.
        time_s: Station time of this snapshot.
    """

    poses: Mapping[str, Pose]
    bodies: Mapping[str, BodyStatus]
    counts: MocapCounts
    rate_hz: float | None
    latency_median_s: float | None
    latency_max_s: float | None
    active_warnings: frozenset[tuple[str, str]]
    recent_warnings: tuple[MocapWarning, ...]
    frame_number: int | None
    frame_capture_time_s: float | None
    frame_receive_time_s: float | None
    running: bool
    error: str | None
    time_s: float


class MocapSource:
    """Per-vehicle world poses from one mocap stream, published by one thread.

    Args:
        reader: Where frames come from (opened and closed by the thread).
        config: Mapping, transform, monitoring bands, gates.
        clock: Station monotonic clock (s); must be the readers' clock.
        on_warning: Called (on the mocap thread) with each warning transition.
        on_publish: Called (on the mocap thread) with each snapshot made after a frame.
        check_period_s: Longest wait for a frame before the monitors run anyway.
    """

    def __init__(
        self,
        reader: FrameReader,
        config: MocapConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        on_warning: Callable[[MocapWarning], None] | None = None,
        on_publish: Callable[[MocapSnapshot], None] | None = None,
        check_period_s: float = 0.02,
    ) -> None:
        if not check_period_s > 0.0:
            raise ValueError(f"check_period_s must be positive, got {check_period_s}")
        self.config = config
        self.description = reader.description
        self._reader = reader
        self._clock = clock
        self._on_warning = on_warning
        self._on_publish = on_publish
        self._check_period_s = check_period_s
        self._stop = threading.Event()
        self._opened = threading.Event()
        self._published_cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._open_error: MocapError | None = None
        # ---- owned by the mocap thread ----
        self._tracker = MocapTracker(config)
        self._recent: deque[MocapWarning] = deque(maxlen=RECENT_WARNINGS)
        self._error: str | None = None
        now = clock()
        self._snapshot = self._build(now, running=False)

    # ---- constructors ------------------------------------------------------------

    @classmethod
    def from_motioncapture(
        cls,
        kind: str,
        config: MocapConfig,
        *,
        options: Mapping[str, str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_warning: Callable[[MocapWarning], None] | None = None,
        on_publish: Callable[[MocapSnapshot], None] | None = None,
    ) -> MocapSource:
        """A source reading ``motioncapture.connect(kind, options)`` (vicon, optitrack,
        qualisys, vrpn, ..., ``mock``)."""
        reader = MotionCaptureReader(kind, options=options, clock=clock)
        return cls(reader, config, clock=clock, on_warning=on_warning, on_publish=on_publish)

    @classmethod
    def from_sim_stream(
        cls,
        server: tuple[str, int],
        config: MocapConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        shared_clock: bool = True,
        on_warning: Callable[[MocapWarning], None] | None = None,
        on_publish: Callable[[MocapSnapshot], None] | None = None,
    ) -> MocapSource:
        """A source reading :mod:`sim.mocap`'s stream at ``server`` (host, port)."""
        reader = SimStreamReader(server, clock=clock, shared_clock=shared_clock)
        return cls(reader, config, clock=clock, on_warning=on_warning, on_publish=on_publish)

    # ---- lifetime ----------------------------------------------------------------

    def start(self, timeout_s: float = 10.0) -> None:
        """Start the thread and wait until the reader is open.

        Raises:
            MocapError: The reader could not be opened (the thread has ended), or it
                did not open within ``timeout_s``, or the source was already started.
        """
        if self._thread is not None:
            raise MocapError(self.description, "already started")
        self._thread = threading.Thread(
            target=self._run, name=f"mocap-source-{self.description}", daemon=True
        )
        self._thread.start()
        if not self._opened.wait(timeout_s):
            self._stop.set()
            raise MocapError(self.description, f"not open after {timeout_s:g} s")
        if self._open_error is not None:
            raise self._open_error

    def close(self) -> None:
        """Stop the thread and close the reader (idempotent)."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(CLOSE_JOIN_TIMEOUT_S)
            if thread.is_alive():
                _log.warning("%s: mocap thread did not stop in time", self.description)

    def __enter__(self) -> MocapSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- readers' side -----------------------------------------------------------

    @property
    def vehicle_ids(self) -> tuple[str, ...]:
        """The mapped vehicles."""
        return self.config.vehicle_ids

    def snapshot(self) -> MocapSnapshot:
        """The latest snapshot (never blocks)."""
        return self._snapshot

    def pose(self, vehicle_id: str) -> Pose | None:
        """The latest accepted pose of ``vehicle_id`` (however old), or None.

        Raises:
            KeyError: Unknown vehicle.
        """
        self._check_vehicle(vehicle_id)
        return self._snapshot.poses.get(vehicle_id)

    def fresh_pose(self, vehicle_id: str) -> Pose | None:
        """The latest pose if the body has not dropped out (evaluated now), else None."""
        pose = self.pose(vehicle_id)
        if pose is None or self._clock() - pose.time_s > self.config.dropout_timeout_s:
            return None
        return pose

    def dropped_out(self, vehicle_id: str) -> bool:
        """Whether ``vehicle_id``'s body is older than the dropout timeout now (or unseen)."""
        return self.fresh_pose(vehicle_id) is None

    def dropped_out_vehicles(self) -> frozenset[str]:
        """Every vehicle whose body has dropped out now."""
        return frozenset(v for v in self.config.vehicle_ids if self.dropped_out(v))

    def wait_for(self, predicate: Callable[[MocapSnapshot], bool], timeout_s: float) -> bool:
        """Wait until a published snapshot satisfies ``predicate`` (or the timeout)."""
        deadline = self._clock() + timeout_s
        with self._published_cond:
            while True:
                if predicate(self._snapshot):
                    return True
                remaining = deadline - self._clock()
                alive = self._thread is not None and self._thread.is_alive()
                if remaining <= 0.0 or not alive:
                    return bool(predicate(self._snapshot))
                self._published_cond.wait(min(remaining, 0.1))

    def _check_vehicle(self, vehicle_id: str) -> None:
        if vehicle_id not in self.config.vehicle_ids:
            raise KeyError(f"{vehicle_id!r} is not a vehicle of {self.description}")

    # ---- the mocap thread ------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._reader.open()
        except MocapError as e:
            self._open_error = e
            self._error = str(e)
            self._publish(self._clock(), running=False)
            self._opened.set()
            return
        self._opened.set()
        try:
            while not self._stop.is_set():
                frame = self._reader.read(self._check_period_s)
                now = self._clock()
                if frame is not None:
                    self._tracker.update(frame)
                warnings = self._tracker.check(now)
                for warning in warnings:  # told before any snapshot shows it
                    self._recent.append(warning)
                    level = logging.WARNING if warning.active else logging.INFO
                    _log.log(level, "%s: %s", self.description, warning.message)
                    if self._on_warning is not None:
                        self._on_warning(warning)
                snapshot = self._publish(now, running=True)
                if frame is not None and self._on_publish is not None:
                    self._on_publish(snapshot)
        except Exception as e:  # recorded in the snapshot; readers see running=False
            self._error = f"mocap thread failed: {e!r}"
            _log.exception("%s: mocap thread failed", self.description)
        finally:
            self._reader.close()
            self._publish(self._clock(), running=False)

    def _build(self, now: float, *, running: bool) -> MocapSnapshot:
        tracker = self._tracker
        values = tracker.monitor(now)
        frame = tracker.last_frame
        return MocapSnapshot(
            poses=MappingProxyType(tracker.poses()),
            bodies=MappingProxyType(tracker.statuses(now)),
            counts=tracker.counts(
                reader_malformed=self._reader.malformed, reader_overflows=self._reader.overflows
            ),
            rate_hz=values.rate_hz,
            latency_median_s=values.latency_median_s,
            latency_max_s=values.latency_max_s,
            active_warnings=tracker.active_warnings,
            recent_warnings=tuple(self._recent),
            frame_number=None if frame is None else frame.frame_number,
            frame_capture_time_s=None if frame is None else frame.capture_time_s,
            frame_receive_time_s=None if frame is None else frame.receive_time_s,
            running=running,
            error=self._error,
            time_s=now,
        )

    def _publish(self, now: float, *, running: bool) -> MocapSnapshot:
        snapshot = self._build(now, running=running)
        with self._published_cond:
            self._snapshot = snapshot  # one reference swap; readers never lock
            self._published_cond.notify_all()
        return snapshot


__all__ = ["MocapSnapshot", "MocapSource"]
