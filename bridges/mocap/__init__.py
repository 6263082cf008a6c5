"""Motion-capture pose sources: the ``motioncapture`` library or the simulated stream.

:class:`MocapSource` publishes one world-frame :class:`~bridges.base.Pose` (source
``"mocap"``) per mapped vehicle from a thread; :class:`MocapConfig` maps rigid-body names
to vehicles and carries the mocap-to-world :class:`RigidTransform`, the monitoring bands
and the tracking gates.
"""

from __future__ import annotations

from bridges.mocap.config import MocapConfig
from bridges.mocap.filter import VelocityFilter
from bridges.mocap.readers import (
    MOTIONCAPTURE_TYPES,
    FrameReader,
    MotionCaptureReader,
    SimStreamReader,
    decode_flmc,
    mock_rigid_bodies,
)
from bridges.mocap.source import MocapSnapshot, MocapSource
from bridges.mocap.tracker import MocapTracker, MonitorValues
from bridges.mocap.transform import RigidTransform, yaw_of
from bridges.mocap.types import (
    BodyStatus,
    MocapCounts,
    MocapError,
    MocapWarning,
    RawBody,
    RawFrame,
)

__all__ = [
    "MOTIONCAPTURE_TYPES",
    "BodyStatus",
    "FrameReader",
    "MocapConfig",
    "MocapCounts",
    "MocapError",
    "MocapSnapshot",
    "MocapSource",
    "MocapTracker",
    "MocapWarning",
    "MonitorValues",
    "MotionCaptureReader",
    "RawBody",
    "RawFrame",
    "RigidTransform",
    "SimStreamReader",
    "VelocityFilter",
    "decode_flmc",
    "mock_rigid_bodies",
    "yaw_of",
]
