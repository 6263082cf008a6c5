"""Velocity from mocap positions: a constant-velocity Kalman filter, the same on each axis.

State per axis: position p (m) and velocity v (m/s); the acceleration is white noise of
spectral density ``accel_noise_mps2²`` (m²/s³), the measurement is the position with
standard deviation ``position_noise_m``. Over a step dt:

    F = [[1, dt], [0, 1]],  Q = q [[dt³/3, dt²/2], [dt²/2, dt]],  H = [1, 0].

With the same noise on every axis the 2×2 covariance is the same for all three axes, so
one covariance and a (3, 2) state suffice. On 1 mm position noise at 100 Hz a plain
finite difference has 0.14 m/s of velocity noise; with ``accel_noise_mps2 = 1`` and
``position_noise_m = 0.002`` (the :class:`~bridges.mocap.MocapConfig` defaults) the
filter's is about 0.04 m/s (tests/bridges/test_mocap_tracker.py); a larger
``accel_noise_mps2`` follows manoeuvres faster and is noisier.
"""

from __future__ import annotations

import math

import numpy as np

from bridges.base import FloatArray


class VelocityFilter:
    """One body's constant-velocity Kalman filter (pure; one owner).

    Args:
        accel_noise_mps2: Standard deviation scale of the white-noise acceleration.
        position_noise_m: Standard deviation of a position measurement.

    Raises:
        ValueError: If a noise is not positive and finite.
    """

    def __init__(self, accel_noise_mps2: float, position_noise_m: float) -> None:
        for name, value in (
            ("accel_noise_mps2", accel_noise_mps2),
            ("position_noise_m", position_noise_m),
        ):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        self._q = accel_noise_mps2**2
        self._r = position_noise_m**2
        self._position = np.zeros(3)
        self._velocity = np.zeros(3)
        # The shared 2x2 covariance [[p00, p01], [p01, p11]] as floats: this runs for
        # every body of every frame, and numpy's per-call overhead dominates at 2x2.
        self._p00, self._p01, self._p11 = 1.0, 0.0, 1.0
        self._time_s: float | None = None

    @property
    def initialised(self) -> bool:
        """Whether a first measurement has been taken."""
        return self._time_s is not None

    @property
    def time_s(self) -> float | None:
        """Time of the last measurement, s."""
        return self._time_s

    @property
    def position_m(self) -> FloatArray:
        """Filtered position (a copy)."""
        return self._position.copy()

    @property
    def velocity_mps(self) -> FloatArray:
        """Filtered velocity (a copy)."""
        return self._velocity.copy()

    @property
    def covariance(self) -> FloatArray:
        """The (2, 2) position/velocity covariance of each axis."""
        return np.array([[self._p00, self._p01], [self._p01, self._p11]])

    def reset(self, position_m: FloatArray, time_s: float) -> None:
        """Start over at ``position_m`` with unknown velocity (0 ± 2 m/s)."""
        self._position = np.array(position_m, dtype=np.float64)
        self._velocity = np.zeros(3)
        self._p00, self._p01, self._p11 = self._r, 0.0, 4.0
        self._time_s = float(time_s)

    def predict_position(self, time_s: float) -> FloatArray:
        """Where the body is expected at ``time_s`` (no update)."""
        if self._time_s is None:
            raise ValueError("filter has no measurement yet")
        dt = max(0.0, time_s - self._time_s)
        return self._position + dt * self._velocity

    def update(self, position_m: FloatArray, time_s: float) -> None:
        """Predict to ``time_s`` and fuse the measured ``position_m``.

        The first measurement initialises the filter; one not later than the last is
        fused without a prediction step.
        """
        if self._time_s is None:
            self.reset(position_m, time_s)
            return
        dt = max(0.0, time_s - self._time_s)
        p00, p01, p11 = self._p00, self._p01, self._p11
        if dt > 0.0:
            # x <- F x;  P <- F P Fᵀ + Q with F = [[1, dt], [0, 1]].
            self._position = self._position + dt * self._velocity
            q = self._q
            p00 = p00 + 2.0 * dt * p01 + dt * dt * p11 + q * dt**3 / 3.0
            p01 = p01 + dt * p11 + q * dt * dt / 2.0
            p11 = p11 + q * dt
            self._time_s = float(time_s)
        # H = [1, 0]:  S = p00 + r,  K = [p00, p01] / S.
        s = p00 + self._r
        k0, k1 = p00 / s, p01 / s
        innovation = np.asarray(position_m, dtype=np.float64) - self._position
        self._position = self._position + k0 * innovation
        self._velocity = self._velocity + k1 * innovation
        # P <- (I - K H) P.
        self._p00, self._p01, self._p11 = (1.0 - k0) * p00, (1.0 - k0) * p01, p11 - k1 * p01


__all__ = ["VelocityFilter"]
