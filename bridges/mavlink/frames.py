"""ENU ↔ NED: the one place in the project that converts between the two frames.

The station's world frame is ENU (x east, y north, z up); MAVLink's local frame is NED
(x north, y east, z down). Both are right-handed, so the map is a fixed permutation
with a sign flip:

    x_ned = y_enu,   y_ned = x_enu,   z_ned = −z_enu

and it is its own inverse. Yaw is measured in ENU from east, counter-clockwise (about
+z up), and in NED from north, clockwise (about +z down):

    yaw_ned = π/2 − yaw_enu        (also its own inverse)

Angles come back wrapped to [−π, π).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# NED component i is ENU component _PERMUTATION[i] (the same holds from NED to ENU).
_PERMUTATION = (1, 0, 2)


def _swap(vectors: ArrayLike, name: str) -> FloatArray:
    v = np.asarray(vectors, dtype=np.float64)
    if v.shape != (3,) and (v.ndim != 2 or v.shape[1] != 3):
        raise ValueError(f"{name} must have shape (3,) or (n, 3), got {v.shape}")
    # Index, do not multiply by a matrix: 0 * inf is NaN and would leak one bad component
    # into the others; a permutation with a sign flip is exact.
    out = v[..., _PERMUTATION].copy()
    out[..., 2] = -out[..., 2]
    return out


def enu_to_ned(vectors_enu: ArrayLike) -> FloatArray:
    """Convert vectors from ENU to NED.

    Args:
        vectors_enu: One vector of shape (3,) or n vectors of shape (n, 3), in ENU
            (positions in m, velocities in m/s, accelerations in m/s², ...).

    Returns:
        A new float64 array of the same shape, in NED.

    Raises:
        ValueError: If the shape is neither (3,) nor (n, 3).
    """
    return _swap(vectors_enu, "vectors_enu")


def ned_to_enu(vectors_ned: ArrayLike) -> FloatArray:
    """Convert vectors from NED to ENU.

    Args:
        vectors_ned: One vector of shape (3,) or n vectors of shape (n, 3), in NED.

    Returns:
        A new float64 array of the same shape, in ENU.

    Raises:
        ValueError: If the shape is neither (3,) nor (n, 3).
    """
    return _swap(vectors_ned, "vectors_ned")


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to [−π, π) (rad)."""
    wrapped = (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
    # The float modulo can round a value just below π up to exactly π.
    return -math.pi if wrapped >= math.pi else wrapped


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Yaw in NED (from north, clockwise; rad in [−π, π)) of an ENU yaw (from east, CCW)."""
    return wrap_angle(math.pi / 2.0 - float(yaw_enu_rad))


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Yaw in ENU (from east, CCW; rad in [−π, π)) of a NED yaw (from north, clockwise)."""
    return wrap_angle(math.pi / 2.0 - float(yaw_ned_rad))


__all__ = ["enu_to_ned", "ned_to_enu", "wrap_angle", "yaw_enu_to_ned", "yaw_ned_to_enu"]
