"""The pure core of a mocap source: raw frames in, world poses, statuses and warnings out.

:class:`MocapTracker` owns no thread, socket or clock: :meth:`MocapTracker.update` takes
one :class:`~bridges.mocap.types.RawFrame`, :meth:`MocapTracker.check` the current time,
so tests drive it frame by frame. Per frame:

1. Frame numbers: a gap counts missed frames; an older frame than the last is dropped.
2. Names: a body whose name is not in the mapping is counted and never assigned; a name
   that appears twice in one frame is dropped (both records).
3. Values: NaN / inf positions or attitudes are rejected and counted.
4. Transform: position and attitude into the world frame (once, here).
5. Gate: an established track accepts a sample only within
   ``gate_m + max_speed_mps · dt`` of its prediction, so a swapped or mislabelled body
   (another vehicle's position under this name) is rejected and counted. A new or lost
   track needs ``reacquire_frames`` consecutive consistent samples, and a lost one must
   reappear within ``gate_m + max_speed_mps · (time since last seen)`` of where it was,
   Any sample nearer to where another body was last seen than to where this one
   should be is rejected too: the gate widens with time, and a swap that lasts must
   not hand one vehicle the other's track.
6. Velocity: each accepted sample updates the body's constant-velocity Kalman filter;
   the published pose has the measured position and the filtered velocity.

Monitoring (:meth:`MocapTracker.check`): frame rate (frames received in the last
``window_s``) against ``rate_band_hz``; median capture-to-receive latency over the window
against ``max_latency_s``; per vehicle, dropout when the last accepted sample is older
than ``dropout_timeout_s``. Each returns a :class:`~bridges.mocap.types.MocapWarning`
when it leaves its band and another when it comes back; nothing is reported during the
first ``window_s`` after the first check (start-up).
"""

from __future__ import annotations

import math
import statistics
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from bridges.base import FloatArray, Pose
from bridges.mocap.config import MocapConfig
from bridges.mocap.filter import VelocityFilter
from bridges.mocap.transform import yaw_of
from bridges.mocap.types import BodyStatus, MocapCounts, MocapWarning, RawBody, RawFrame

SOURCE = "mocap"
_MAX_UNKNOWN_NAMES = 16
_FRAME_NUMBER_MODULUS = 1 << 32


def _distance(a: FloatArray, b: FloatArray) -> float:
    d = a - b
    return math.sqrt(float(d @ d))


class _Track:
    """One vehicle's body: filter, acceptance state, counters (tracker-owned)."""

    __slots__ = (
        "accepted",
        "candidate",
        "consecutive",
        "filter",
        "jump_rejected",
        "last_position",
        "last_sample_s",
        "last_seen_s",
        "latency_s",
        "nan_rejected",
        "pose",
        "tracking",
    )

    def __init__(self, config: MocapConfig) -> None:
        self.filter = VelocityFilter(config.accel_noise_mps2, config.position_noise_m)
        self.candidate = False  # the filter holds a not yet accepted candidate track
        self.tracking = False
        self.consecutive = 0
        self.last_seen_s: float | None = None  # receive time of the last accepted sample
        self.last_sample_s: float | None = None  # its sample (capture) time
        self.last_position: FloatArray | None = None
        self.pose: Pose | None = None
        self.latency_s: float | None = None
        self.accepted = 0
        self.nan_rejected = 0
        self.jump_rejected = 0


@dataclass(frozen=True, slots=True)
class MonitorValues:
    """The windowed stream measurements at one time.

    Attributes:
        rate_hz: Frames received per second over the window, or None before a full
            window has passed.
        latency_median_s: Median capture-to-receive latency over the window, or None.
        latency_max_s: Largest latency over the window, or None.
    """

    rate_hz: float | None
    latency_median_s: float | None
    latency_max_s: float | None


class MocapTracker:
    """Frames in, world poses out (pure; one owner calls every method).

    Args:
        config: Mapping, transform, bands and gates.
    """

    def __init__(self, config: MocapConfig) -> None:
        self._config = config
        self._vehicle_of = dict(config.bodies)
        self._tracks = {vehicle: _Track(config) for vehicle in config.bodies.values()}
        self._body_of = {vehicle: name for name, vehicle in config.bodies.items()}
        self._counts: dict[str, int] = dict.fromkeys(
            (f for f in MocapCounts.__dataclass_fields__ if f != "unknown_names"), 0
        )
        self._unknown_names: set[str] = set()
        self._last_frame_number: int | None = None
        self._frame_times: deque[float] = deque()
        self._latencies: deque[tuple[float, float]] = deque()
        self._started_s: float | None = None
        self._active: dict[tuple[str, str], bool] = {}
        self._last_frame: RawFrame | None = None

    @property
    def config(self) -> MocapConfig:
        """The configuration."""
        return self._config

    @property
    def last_frame(self) -> RawFrame | None:
        """The last frame processed (not dropped as out of order), or None."""
        return self._last_frame

    # ---- frames ----------------------------------------------------------------------

    def update(self, frame: RawFrame) -> None:
        """Process one frame (see the module docstring)."""
        if frame.frame_number is not None and self._last_frame_number is not None:
            gap = (frame.frame_number - self._last_frame_number) % _FRAME_NUMBER_MODULUS
            if gap == 0 or gap > _FRAME_NUMBER_MODULUS // 2:
                self._counts["frames_out_of_order"] += 1
                return
            self._counts["frames_missed"] += gap - 1
        if frame.frame_number is not None:
            self._last_frame_number = frame.frame_number
        self._counts["frames_received"] += 1
        self._last_frame = frame
        now = frame.receive_time_s
        self._frame_times.append(now)
        if frame.latency_s is not None and math.isfinite(frame.latency_s):
            self._latencies.append((now, frame.latency_s))
        names = Counter(body.name for body in frame.bodies)
        for body in frame.bodies:
            vehicle = self._vehicle_of.get(body.name)
            if vehicle is None:
                self._counts["unknown_bodies"] += 1
                if len(self._unknown_names) < _MAX_UNKNOWN_NAMES:
                    self._unknown_names.add(body.name)
                continue
            if names[body.name] > 1:
                self._counts["duplicate_names"] += 1
                continue
            self._process(self._tracks[vehicle], body, frame)

    def _process(self, track: _Track, body: RawBody, frame: RawFrame) -> None:
        cfg = self._config
        quaternion = body.quaternion_wxyz
        finite = bool(np.isfinite(body.position_m).all()) and (
            quaternion is None
            or (bool(np.isfinite(quaternion).all()) and float(quaternion @ quaternion) > 1e-12)
        )
        if not finite:
            track.nan_rejected += 1
            self._counts["nan_rejected"] += 1
            return
        sample_s = (
            body.capture_time_s
            if body.capture_time_s is not None
            else frame.capture_time_s
            if frame.capture_time_s is not None
            else frame.receive_time_s
        )
        position = cfg.transform.apply_point(body.position_m)
        receive_s = frame.receive_time_s
        lost = track.last_seen_s is None or receive_s - track.last_seen_s > cfg.dropout_timeout_s
        if track.tracking and lost:
            track.tracking = False  # dropped out: reacquire from scratch
            track.candidate = False
        if track.tracking or track.candidate:
            filt_time = track.filter.time_s
            assert filt_time is not None
            dt = max(0.0, sample_s - filt_time)
            radius = cfg.gate_m + cfg.max_speed_mps * dt
            if _distance(position, track.filter.predict_position(sample_s)) > radius:
                track.jump_rejected += 1
                self._counts["jump_rejected"] += 1
                if not track.tracking:
                    track.candidate = False  # an inconsistent candidate: start over below
                else:
                    return
        if self._looks_like_another(track, position, sample_s):
            # Nearer to where another body is than to where this one should be: that
            # body under a wrong name. (The gate alone widens with the time since the
            # last accepted sample, so a swap that lasts takes the other's track.)
            track.jump_rejected += 1
            self._counts["jump_rejected"] += 1
            track.candidate = False
            return
        if not track.tracking and not track.candidate:
            if track.last_position is not None and track.last_sample_s is not None:
                # Reappearing: only near where it could have got to.
                radius = cfg.gate_m + cfg.max_speed_mps * max(0.0, sample_s - track.last_sample_s)
                if _distance(position, track.last_position) > radius:
                    track.jump_rejected += 1
                    self._counts["jump_rejected"] += 1
                    return
            track.filter.reset(position, sample_s)
            track.candidate = True
            track.consecutive = 1
        else:
            track.filter.update(position, sample_s)
            track.consecutive += 1
        if not track.tracking:
            if track.consecutive < cfg.reacquire_frames:
                return
            track.tracking = True
            track.candidate = False
            if track.accepted:
                self._counts["reacquisitions"] += 1
        latency = None
        if body.capture_time_s is not None:
            latency = receive_s - body.capture_time_s
        elif frame.latency_s is not None:
            latency = frame.latency_s
        yaw = None
        if quaternion is not None:
            yaw = yaw_of(cfg.transform.apply_quaternion(quaternion))
        track.pose = Pose(position, track.filter.velocity_mps, receive_s, SOURCE, yaw)
        track.last_seen_s = receive_s
        track.last_sample_s = sample_s
        track.last_position = position
        track.latency_s = latency
        track.accepted += 1
        self._counts["bodies_accepted"] += 1

    def _looks_like_another(self, track: _Track, position: FloatArray, sample_s: float) -> bool:
        """Whether ``position`` is nearer to where another body was last seen than to
        where ``track``'s should be (its prediction while tracked, else where it was
        last seen; for a body never seen, within the gate of another)."""
        if track.tracking:
            own = _distance(position, track.filter.predict_position(sample_s))
        elif track.last_position is not None:
            own = _distance(position, track.last_position)
        else:
            own = self._config.gate_m
        if own <= 0.5 * self._config.gate_m:
            return False  # where this body should be: the common case, no search
        return any(
            other is not track
            and other.last_position is not None
            and _distance(position, other.last_position) < own
            for other in self._tracks.values()
        )

    # ---- monitoring ------------------------------------------------------------------

    def monitor(self, now_s: float) -> MonitorValues:
        """The windowed rate and latency at ``now_s`` (prunes the windows)."""
        horizon = now_s - self._config.window_s
        while self._frame_times and self._frame_times[0] <= horizon:
            self._frame_times.popleft()
        while self._latencies and self._latencies[0][0] <= horizon:
            self._latencies.popleft()
        full = self._started_s is not None and now_s - self._started_s >= self._config.window_s
        rate = len(self._frame_times) / self._config.window_s if full else None
        if self._latencies:
            values = [latency for _, latency in self._latencies]
            return MonitorValues(rate, statistics.median(values), max(values))
        return MonitorValues(rate, None, None)

    def check(self, now_s: float) -> list[MocapWarning]:
        """Evaluate rate, latency and dropouts at ``now_s``; the transitions since last time."""
        if self._started_s is None:
            self._started_s = now_s
        values = self.monitor(now_s)
        if now_s - self._started_s < self._config.window_s:
            return []
        cfg = self._config
        low, high = self.rate_band
        out: list[MocapWarning] = []
        if values.rate_hz is not None:
            bad = not low <= values.rate_hz <= high
            out += self._transition(
                now_s,
                "rate",
                "stream",
                bad,
                values.rate_hz,
                f"frame rate {values.rate_hz:.1f} Hz (band {low:g}..{high:g} Hz)",
            )
        if values.latency_median_s is not None:
            bad = values.latency_median_s > cfg.max_latency_s
            out += self._transition(
                now_s,
                "latency",
                "stream",
                bad,
                values.latency_median_s,
                f"median latency {values.latency_median_s * 1e3:.1f} ms "
                f"(limit {cfg.max_latency_s * 1e3:.1f} ms)",
            )
        for vehicle, track in self._tracks.items():
            age = math.inf if track.last_seen_s is None else now_s - track.last_seen_s
            bad = age > cfg.dropout_timeout_s
            shown = age if math.isfinite(age) else -1.0
            text = "never seen" if not math.isfinite(age) else f"last seen {age:.2f} s ago"
            out += self._transition(
                now_s,
                "dropout",
                vehicle,
                bad,
                shown,
                f"{vehicle} ({self._body_of[vehicle]}): {text} "
                f"(timeout {cfg.dropout_timeout_s:g} s)",
            )
        return out

    def _transition(
        self, now_s: float, kind: str, subject: str, bad: bool, value: float, text: str
    ) -> list[MocapWarning]:
        key = (kind, subject)
        if self._active.get(key, False) == bad:
            return []
        self._active[key] = bad
        message = text if bad else f"{text}: back in band"
        return [MocapWarning(now_s, kind, subject, bad, value, message)]

    @property
    def rate_band(self) -> tuple[float, float]:
        """(low, high) acceptable frame rate, Hz."""
        band = self._config.rate_band_hz
        assert band is not None  # MocapConfig fills it in
        return band

    @property
    def active_warnings(self) -> frozenset[tuple[str, str]]:
        """(kind, subject) of every warning currently raised."""
        return frozenset(key for key, on in self._active.items() if on)

    # ---- results ---------------------------------------------------------------------

    def poses(self) -> dict[str, Pose]:
        """The latest accepted pose of every vehicle that has one (world frame)."""
        return {v: t.pose for v, t in self._tracks.items() if t.pose is not None}

    def statuses(self, now_s: float) -> dict[str, BodyStatus]:
        """Every vehicle's body status at ``now_s``."""
        timeout = self._config.dropout_timeout_s
        return {
            vehicle: BodyStatus(
                vehicle_id=vehicle,
                body_name=self._body_of[vehicle],
                last_seen_s=t.last_seen_s,
                tracking=t.tracking,
                dropped_out=t.last_seen_s is None or now_s - t.last_seen_s > timeout,
                accepted=t.accepted,
                nan_rejected=t.nan_rejected,
                jump_rejected=t.jump_rejected,
                latency_s=t.latency_s,
                time_s=now_s,
            )
            for vehicle, t in self._tracks.items()
        }

    def counts(self, *, reader_malformed: int = 0, reader_overflows: int = 0) -> MocapCounts:
        """The counters (with the reader's, which the tracker does not see)."""
        values = dict(self._counts)
        values["reader_malformed"] = reader_malformed
        values["reader_overflows"] = reader_overflows
        return MocapCounts(**values, unknown_names=tuple(sorted(self._unknown_names)))


__all__ = ["MocapTracker", "MonitorValues"]
