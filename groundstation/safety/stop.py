"""The stop a braking vehicle flies: the same duration for every vehicle of the flock.

Braking each vehicle at the full bound ū along its own velocity stops a fast vehicle
later and further than a slow one: a pair that was flying in formation with different
speeds (a flock turning, or making room around an obstacle) closes in by
|v_i|v_i| - v_j|v_j|| / 2ū while it stops, and a flock whose controllers all failed at
once brakes out of formation. The stop here gives every vehicle the same duration
T = v̄/ū and a deceleration proportional to its velocity,

    v_i(t) = v_i(0) (1 - t/T),    q_i(t) = q_i(0) + v_i(0) s(t),    s(t) = t - t²/2T,

for 0 ≤ t ≤ T, then a hover at q_i(0) + v_i(0) T/2. Every vehicle of the flock runs
on the same clock s(t), so for two vehicles that start braking together the relative
position moves on the straight segment q_ij(0) + v_ij(0) s, 0 ≤ s ≤ T/2: the pair is
exactly as close as it would be after T/2 s of flying on at its present velocities, and
no closer, whatever their speeds. The deceleration |v_i(0)|/T never exceeds ū because
|v_i(0)| ≤ v̄. (The stop covers |v| T/2 ≥ |v|²/2ū: up to twice the distance of a
full-bound stop for a slow vehicle, the price of the common clock.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from groundstation.control.types import FloatArray


@dataclass(frozen=True, slots=True)
class StopProfile:
    """A time-scaled stop from a measured state.

    Attributes:
        start_s: Station time the stop began.
        position_m: (m,) position when it began.
        velocity_mps: (m,) velocity when it began, clipped to v̄ in norm.
        duration_s: T, the same for the whole flock (v̄/ū).
    """

    start_s: float
    position_m: FloatArray
    velocity_mps: FloatArray
    duration_s: float

    @classmethod
    def begin(
        cls,
        start_s: float,
        position_m: FloatArray,
        velocity_mps: FloatArray,
        max_speed_mps: float,
        max_accel_mps2: float,
    ) -> StopProfile:
        """The stop of a vehicle at ``position_m`` moving at ``velocity_mps``.

        Raises:
            ValueError: On a non-finite state or non-positive limits.
        """
        if not (max_speed_mps > 0.0 and max_accel_mps2 > 0.0):
            raise ValueError("the speed and acceleration bounds must be positive")
        p = np.array(position_m, dtype=float)
        v = np.array(velocity_mps, dtype=float)
        if not (np.isfinite(p).all() and np.isfinite(v).all()):
            raise ValueError("a stop needs a finite position and velocity")
        speed = float(np.linalg.norm(v))
        if speed > max_speed_mps:  # measured a little above v̄: stop from v̄
            v *= max_speed_mps / speed
        p.flags.writeable = False
        v.flags.writeable = False
        return cls(start_s, p, v, max_speed_mps / max_accel_mps2)

    @property
    def end_m(self) -> FloatArray:
        """Where the stop ends and the vehicle hovers: q(0) + v(0) T/2."""
        return self.position_m + 0.5 * self.duration_s * self.velocity_mps

    def at(self, time_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity and acceleration of the stop at ``time_s``."""
        big_t = self.duration_s
        t = min(max(time_s - self.start_s, 0.0), big_t)
        v0 = self.velocity_mps
        position = self.position_m + v0 * (t - t * t / (2.0 * big_t))
        velocity = v0 * (1.0 - t / big_t)
        accel = -v0 / big_t if t < big_t else np.zeros_like(v0)
        return position, velocity, accel


__all__ = ["StopProfile"]
