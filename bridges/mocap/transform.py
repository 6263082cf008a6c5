"""The rigid transform from a motion-capture frame to the station's world frame.

``p_world = R @ p_mocap + t``: R is a proper rotation (orthonormal, det +1), t the mocap
origin expressed in the world frame (m). Orientations compose the same way:
``q_world = q_R ⊗ q_mocap``. Quaternions are (w, x, y, z), as the ``motioncapture``
library reports them. The transform is configured per mission and applied exactly once,
in :mod:`bridges.mocap`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from bridges.base import FloatArray

_ORTHONORMAL_TOL = 1e-6


def _readonly(array: np.ndarray) -> FloatArray:
    out = np.array(array, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product a ⊗ b of two (w, x, y, z) quaternions."""
    w1, x1, y1, z1 = np.asarray(a, dtype=np.float64)
    w2, x2, y2, z2 = np.asarray(b, dtype=np.float64)
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quaternion_from_rotation(rotation: ArrayLike) -> FloatArray:
    """The unit (w, x, y, z) quaternion of a proper rotation matrix (w >= 0)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = float(np.trace(m))
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    out = np.array(q, dtype=np.float64)
    out /= np.linalg.norm(out)
    return -out if out[0] < 0.0 else out


def rotation_from_quaternion(quaternion_wxyz: ArrayLike) -> FloatArray:
    """The rotation matrix of a (w, x, y, z) quaternion (normalised first).

    Raises:
        ValueError: If it is not 4 finite numbers with a non-zero norm.
    """
    q = np.asarray(quaternion_wxyz, dtype=np.float64).reshape(-1)
    norm = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
    if q.shape != (4,) or not np.all(np.isfinite(q)) or norm < 1e-9:
        raise ValueError(f"not a quaternion: {quaternion_wxyz!r}")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_of(quaternion_wxyz: ArrayLike) -> float:
    """Heading (rad, about z from x, counter-clockwise) of a z-up (w, x, y, z) attitude."""
    w, x, y, z = np.asarray(quaternion_wxyz, dtype=np.float64)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True, slots=True)
class RigidTransform:
    """``p_world = rotation @ p_mocap + translation_m`` (a proper rigid transform).

    Attributes:
        rotation: (3, 3) read-only rotation matrix, world-from-mocap.
        translation_m: (3,) read-only translation: the mocap origin in the world, m.

    Raises:
        ValueError: If the rotation is not orthonormal with determinant +1, or the
            translation is not 3 finite numbers.
    """

    rotation: FloatArray
    translation_m: FloatArray
    _quaternion: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        rotation = np.array(self.rotation, dtype=np.float64)
        if rotation.shape != (3, 3) or not np.all(np.isfinite(rotation)):
            raise ValueError(f"rotation must be a finite 3x3 matrix, got {self.rotation!r}")
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=_ORTHONORMAL_TOL):
            raise ValueError("rotation is not orthonormal")
        if np.linalg.det(rotation) < 0.0:
            raise ValueError("rotation has determinant -1 (a reflection, e.g. a left-handed frame)")
        translation = np.array(self.translation_m, dtype=np.float64).reshape(-1)
        if translation.shape != (3,) or not np.all(np.isfinite(translation)):
            raise ValueError(f"translation_m must be 3 finite numbers, got {self.translation_m!r}")
        object.__setattr__(self, "rotation", _readonly(rotation))
        object.__setattr__(self, "translation_m", _readonly(translation))
        object.__setattr__(self, "_quaternion", _readonly(quaternion_from_rotation(rotation)))

    @classmethod
    def identity(cls) -> RigidTransform:
        """The mocap frame is the world frame."""
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_quaternion(
        cls, quaternion_wxyz: ArrayLike, translation_m: ArrayLike = (0.0, 0.0, 0.0)
    ) -> RigidTransform:
        """From the world-from-mocap rotation as a (w, x, y, z) quaternion."""
        return cls(rotation_from_quaternion(quaternion_wxyz), np.asarray(translation_m))

    @classmethod
    def from_yaw(cls, yaw_rad: float, translation_m: ArrayLike = (0.0, 0.0, 0.0)) -> RigidTransform:
        """A mocap frame that is z up like the world, turned by ``yaw_rad`` about z."""
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        return cls(
            np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.asarray(translation_m)
        )

    @classmethod
    def y_up(cls, translation_m: ArrayLike = (0.0, 0.0, 0.0)) -> RigidTransform:
        """A y-up mocap frame (OptiTrack Motive's default): x_w = x_m, y_w = −z_m, z_w = y_m."""
        return cls(
            np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
            np.asarray(translation_m),
        )

    def inverse(self) -> RigidTransform:
        """The mocap-from-world transform."""
        rotation_t = self.rotation.T
        return RigidTransform(rotation_t, -rotation_t @ self.translation_m)

    def compose(self, inner: RigidTransform) -> RigidTransform:
        """``self ∘ inner``: apply ``inner`` first, then ``self``."""
        return RigidTransform(
            self.rotation @ inner.rotation, self.rotation @ inner.translation_m + self.translation_m
        )

    def apply_point(self, position_mocap_m: ArrayLike) -> FloatArray:
        """World position(s) of mocap position(s): (3,) or (N, 3)."""
        p = np.asarray(position_mocap_m, dtype=np.float64)
        return p @ self.rotation.T + self.translation_m

    def apply_vector(self, vector_mocap: ArrayLike) -> FloatArray:
        """World components of a mocap-frame vector (velocity, ...): rotation only."""
        return np.asarray(vector_mocap, dtype=np.float64) @ self.rotation.T

    def apply_quaternion(self, quaternion_wxyz: ArrayLike) -> FloatArray:
        """World attitude (w, x, y, z) of a body whose mocap attitude is given."""
        return quaternion_multiply(self._quaternion, quaternion_wxyz)


__all__ = [
    "RigidTransform",
    "quaternion_from_rotation",
    "quaternion_multiply",
    "rotation_from_quaternion",
    "yaw_of",
]
