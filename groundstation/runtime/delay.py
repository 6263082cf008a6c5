"""Delay compensation: the state a vehicle will be in when the next setpoint acts.

The paper's model (3) applies u(k) at once. A real autopilot acts on a setpoint a dead
time θ after the station sends it (ArduCopter in GUIDED: about 0.2 s, measured by
``benchmarks/bench_autopilot_dynamics.py``), and the pose the station plans from is
already some milliseconds old. Planning from that pose, the controllers plan a
trajectory that starts where the vehicle was, while the accelerations already sent
carry it on for θ + the pose's age before the new input takes hold: every plan is off
by that stretch, which is what a flock that keeps its separation exactly in the model
loses in the air.

So the station plans from the prediction: the measured state moved on through the
accelerations it has sent and the vehicle has yet to act on (the standard Smith-predictor
arrangement for MPC with input delay). The input the controllers return then acts on
the state they planned from, and the invariants of the control core hold for the flight
as they hold in the model. With θ = 0 only the pose's age is compensated.
"""

from __future__ import annotations

import itertools
from collections import deque

import numpy as np

from groundstation.control.model import FloatArray

__all__ = ["InputHistory"]


class InputHistory:
    """The horizontal accelerations sent to one vehicle, and when (station clock).

    Args:
        delay_s: The autopilot's dead time θ between a setpoint's sending and its
            effect.
        keep: How many setpoints are remembered (they cover θ + the pose's age).
    """

    def __init__(self, delay_s: float, keep: int = 64) -> None:
        if not (np.isfinite(delay_s) and delay_s >= 0.0):
            raise ValueError(f"delay_s must be finite and >= 0, got {delay_s}")
        self.delay_s = float(delay_s)
        self._sent: deque[tuple[float, FloatArray]] = deque(maxlen=keep)

    def record(self, t: float, accel_mps2: FloatArray) -> None:
        """A setpoint with horizontal acceleration ``accel_mps2`` was sent at ``t``."""
        if self._sent and t < self._sent[-1][0]:
            raise ValueError("setpoints must be recorded in time order")
        self._sent.append((float(t), np.array(accel_mps2, dtype=float)))

    def acting(self, t: float) -> FloatArray:
        """The acceleration the vehicle acts on at ``t``: the last one sent by t − θ
        (zero before the first)."""
        due = t - self.delay_s
        a = np.zeros(2)
        for sent_t, accel in self._sent:
            if sent_t > due:
                break
            a = accel
        return a

    def predict(
        self, position_m: FloatArray, velocity_mps: FloatArray, t_pose: float, t_effect: float
    ) -> tuple[FloatArray, FloatArray]:
        """The state at ``t_effect`` from the state measured at ``t_pose``, under the
        accelerations the vehicle acts on in between (exact for piecewise-constant
        accelerations, the double integrator of (3))."""
        p = np.array(position_m, dtype=float)
        v = np.array(velocity_mps, dtype=float)
        if t_effect <= t_pose:
            return p, v
        # The instants in (t_pose, t_effect) at which the acting acceleration changes.
        edges = [t_pose]
        edges += [t + self.delay_s for t, _ in self._sent if t_pose < t + self.delay_s < t_effect]
        edges.append(t_effect)
        for t0, t1 in itertools.pairwise(edges):
            dt = t1 - t0
            a = self.acting(t0)
            p = p + v * dt + 0.5 * a * dt * dt
            v = v + a * dt
        return p, v

    def coast(
        self, position_m: FloatArray, velocity_mps: FloatArray, t_pose: float, now: float
    ) -> tuple[FloatArray, FloatArray]:
        """The best guess of the state of a vehicle the station no longer measures (its
        pose lost or old): the state at ``t_pose`` moved on through the accelerations
        sent since, up to the moment the last of them took hold (or ``now``, if that
        is sooner). What the vehicle does after that is its own (a failsafe, a landing),
        so the guess stops there."""
        if not self._sent:
            return np.array(position_m, dtype=float), np.array(velocity_mps, dtype=float)
        t_end = min(now, self._sent[-1][0] + self.delay_s)
        return self.predict(position_m, velocity_mps, t_pose, t_end)
