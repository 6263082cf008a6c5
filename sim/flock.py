"""The double-integrator flock simulator (paper eq. (1)-(3)).

Every vehicle is a point mass with state x_i = [q_i, p_i] driven by an acceleration
u_i held constant over one sample (zero-order hold). Arrays are world frame (ENU),
metres and seconds; the leading axis indexes vehicles.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import numpy as np

from groundstation.control.types import FlockState, Obstacle
from groundstation.errors import ModelError


def step_flock(state: FlockState, input_mps2: np.ndarray, sample_time_s: float) -> FlockState:
    """Advance every vehicle by one sample with the input held constant.

    Implements (3), q⁺ = q + T_s p + T_s²/2 u and p⁺ = p + T_s u, which is the exact
    zero-order-hold discretisation of the double integrator (1). No limits are
    enforced here: clamping commands is the controller's and safety layer's job,
    and the metrics count any violation.

    Args:
        state: Positions (n, m) in m and velocities (n, m) in m/s at sample k.
        input_mps2: (n, m) accelerations u_i(k) in m/s², applied from k to k+1.
        sample_time_s: Sample time T_s in seconds, finite and positive.

    Returns:
        The flock state at sample k+1.

    Raises:
        ModelError: If the input has the wrong shape, or the input or the sample
            time is not finite, or the sample time is not positive.
    """
    ts = _time_s(sample_time_s, "sample_time_s", allow_zero=False)
    u = np.asarray(input_mps2, dtype=np.float64)
    if u.shape != state.position_m.shape:
        raise ModelError(f"input_mps2 must have shape {state.position_m.shape}, got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ModelError("input_mps2 contains NaN or inf")
    if not (np.all(np.isfinite(state.position_m)) and np.all(np.isfinite(state.velocity_mps))):
        raise ModelError("flock state contains NaN or inf")
    # (3): x(k+1) = A x(k) + B u(k) with A = [[1, T_s], [0, 1]] ⊗ I, B = [T_s²/2, T_s] ⊗ I.
    position_m = state.position_m + ts * state.velocity_mps + (0.5 * ts * ts) * u
    velocity_mps = state.velocity_mps + ts * u
    return FlockState(position_m, velocity_mps)


def advance_obstacles(obstacles: Sequence[Obstacle], dt_s: float) -> tuple[Obstacle, ...]:
    """Move every obstacle ``dt_s`` seconds ahead at its constant velocity (17).

    Args:
        obstacles: Obstacles now (positions in m, velocities in m/s).
        dt_s: Time step in seconds, finite and non-negative.

    Returns:
        The obstacles ``dt_s`` later, in the same order.

    Raises:
        ModelError: If ``dt_s`` is negative or not finite.
    """
    dt = _time_s(dt_s, "dt_s", allow_zero=True)
    return tuple(obstacle.at(dt) for obstacle in obstacles)


def _time_s(value: object, name: str, *, allow_zero: bool) -> float:
    """``value`` as a finite, positive (or non-negative) float, else a ModelError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ModelError(f"{name} must be a number of seconds, got {value!r}")
    out = float(value)
    if not math.isfinite(out) or out < 0.0 or (out == 0.0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise ModelError(f"{name} must be finite and {bound}, got {value!r}")
    return out
