"""Frozen types that cross the mocap package's module lines, and its exception.

Times are on the station's monotonic clock (s). Positions in a :class:`RawBody` are in
the *mocap* frame; everything after the tracker is in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bridges.base import FloatArray
from groundstation.errors import GroundStationError


class MocapError(GroundStationError):
    """A motion-capture source cannot be opened or read.

    Attributes:
        source: Which source (``"vicon@10.0.0.5"``, ``"sim@127.0.0.1:40000"``, ...).
        reason: What went wrong.
    """

    def __init__(self, source: str, reason: str) -> None:
        super().__init__(f"{source}: {reason}")
        self.source = source
        self.reason = reason


def _readonly(values: object, size: int) -> FloatArray:
    out = np.array(values, dtype=np.float64, copy=True).reshape(-1)
    if out.shape != (size,):
        raise ValueError(f"expected {size} numbers, got {out.shape}")
    out.setflags(write=False)
    return out


@dataclass(frozen=True, slots=True)
class RawBody:
    """One rigid body as the mocap system reported it (may be NaN: the tracker checks).

    Attributes:
        name: The mocap system's name of the body.
        position_m: (3,) position in the mocap frame.
        quaternion_wxyz: (4,) attitude in the mocap frame, or None if not reported.
        capture_time_s: When this body was captured (station clock), or None (then the
            frame's capture time, or its receive time, stands in).
    """

    name: str
    position_m: FloatArray
    quaternion_wxyz: FloatArray | None = None
    capture_time_s: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", _readonly(self.position_m, 3))
        if self.quaternion_wxyz is not None:
            object.__setattr__(self, "quaternion_wxyz", _readonly(self.quaternion_wxyz, 4))


@dataclass(frozen=True, slots=True)
class RawFrame:
    """One frame of a mocap system.

    Attributes:
        receive_time_s: When the station received it.
        bodies: Every body in it.
        frame_number: The system's frame counter, or None if it has none.
        capture_time_s: When it was captured (station clock), or None.
        latency_s: Capture-to-receive latency, or None if unknown.
    """

    receive_time_s: float
    bodies: tuple[RawBody, ...]
    frame_number: int | None = None
    capture_time_s: float | None = None
    latency_s: float | None = None


@dataclass(frozen=True, slots=True)
class MocapWarning:
    """A monitored quantity left (``active``) or re-entered (not ``active``) its band.

    Attributes:
        time_s: Station time of the transition.
        kind: ``"rate"``, ``"latency"`` or ``"dropout"``.
        subject: ``"stream"`` or the vehicle id.
        active: True when raised, False when cleared.
        value: The measured value (Hz, s, or the body's age in s).
        message: A human sentence with the value and the band.
    """

    time_s: float
    kind: str
    subject: str
    active: bool
    value: float
    message: str


@dataclass(frozen=True, slots=True)
class BodyStatus:
    """The tracking state of one vehicle's rigid body.

    Attributes:
        vehicle_id: The vehicle.
        body_name: Its rigid body's name.
        last_seen_s: Receive time of the last accepted sample, or None.
        tracking: Whether the track is established (published poses).
        dropped_out: Whether, at ``time_s``, the body is older than the dropout timeout
            (or was never seen).
        accepted: Samples accepted.
        nan_rejected: Samples rejected for NaN / inf values or not tracked.
        jump_rejected: Samples rejected by the innovation gate (a swapped name, a
            reflection, a mislabelled marker set).
        latency_s: Capture-to-receive latency of the last accepted sample, or None.
        time_s: When this status was evaluated.
    """

    vehicle_id: str
    body_name: str
    last_seen_s: float | None
    tracking: bool
    dropped_out: bool
    accepted: int
    nan_rejected: int
    jump_rejected: int
    latency_s: float | None
    time_s: float

    def age_s(self, now_s: float) -> float:
        """Age of the last accepted sample at ``now_s`` (inf if never seen)."""
        return float("inf") if self.last_seen_s is None else now_s - self.last_seen_s


@dataclass(frozen=True, slots=True)
class MocapCounts:
    """Counters of a mocap source since start.

    Attributes:
        frames_received: Frames the tracker processed.
        frames_missed: Frames the stream numbered but that never arrived (gaps).
        frames_out_of_order: Frames older than one already processed (dropped).
        bodies_accepted: Samples of mapped bodies accepted.
        unknown_bodies: Samples under a name that is not in the mapping (never assigned).
        duplicate_names: Samples dropped because their name appeared twice in a frame.
        nan_rejected: Samples with NaN / inf values or flagged not tracked.
        jump_rejected: Samples outside the innovation gate.
        reacquisitions: Tracks re-established after a dropout.
        reader_malformed: Datagrams or frames the reader could not decode.
        reader_overflows: Frames the reader had to drop because the tracker fell behind.
        unknown_names: Up to 16 of the unknown names seen, sorted.
    """

    frames_received: int = 0
    frames_missed: int = 0
    frames_out_of_order: int = 0
    bodies_accepted: int = 0
    unknown_bodies: int = 0
    duplicate_names: int = 0
    nan_rejected: int = 0
    jump_rejected: int = 0
    reacquisitions: int = 0
    reader_malformed: int = 0
    reader_overflows: int = 0
    unknown_names: tuple[str, ...] = ()


__all__ = [
    "BodyStatus",
    "MocapCounts",
    "MocapError",
    "MocapWarning",
    "RawBody",
    "RawFrame",
]
