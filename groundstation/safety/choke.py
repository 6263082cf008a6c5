"""The one choke point every outgoing setpoint passes through.

:func:`choke` guarantees that what reaches a bridge is finite and inside the declared
limits of the vehicle, whatever a controller produced:

* anything non-finite (NaN or ±inf in the velocity, the acceleration or the yaw) makes
  the whole setpoint unusable, and it is replaced by :meth:`Setpoint.hover`;
* the horizontal velocity and acceleration are scaled along their own direction so
  that their norms stay within ``max_speed_mps`` and ``max_accel_mps2``;
* the vertical components are clamped separately (climb, descent, vertical accel);
* a yaw outside [-π, π] is wrapped into it (the wire formats carry float32 angles,
  and a finite but huge yaw would overflow there).

A setpoint that is already within the limits comes out as the very same object.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridges.base import Setpoint

# A clamped norm is aimed this far below its bound so that rounding never pushes the
# scaled vector over it.
_SHRINK = 1.0 - 1e-12


@dataclass(frozen=True, slots=True)
class VehicleLimits:
    """What one vehicle may be commanded to do, in the world frame (ENU).

    Attributes:
        max_speed_mps: Bound v̄ on the horizontal speed (norm of the xy velocity).
        max_accel_mps2: Bound ū on the horizontal acceleration (norm of the xy accel).
        max_climb_mps: Bound on the upward velocity (+z).
        max_descent_mps: Bound on the downward velocity (−z), as a positive number.
        max_vertical_accel_mps2: Bound on |accel z|.

    Raises:
        ValueError: If any bound is not finite or not positive.
    """

    max_speed_mps: float
    max_accel_mps2: float
    max_climb_mps: float = 1.0
    max_descent_mps: float = 0.7
    max_vertical_accel_mps2: float = 1.0

    def __post_init__(self) -> None:
        for name in (
            "max_speed_mps",
            "max_accel_mps2",
            "max_climb_mps",
            "max_descent_mps",
            "max_vertical_accel_mps2",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"VehicleLimits.{name} must be a number, got {value!r}")
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"VehicleLimits.{name} must be finite and > 0, got {value!r}")
            object.__setattr__(self, name, float(value))


@dataclass(frozen=True, slots=True)
class ChokeResult:
    """What :func:`choke` let out.

    Attributes:
        setpoint: The setpoint that may go out: finite and within the limits, always.
        clamped: Some component was scaled or clamped into the limits (or the yaw was
            wrapped into [-π, π]).
        replaced: The input was unusable (non-finite) and was replaced by a hover setpoint.
        reason: ``""`` when the input passed unchanged, else what was done and why, with
            numbers and units.
        excess: How far the worst clamped component was beyond its bound, relative
            (0.05 = 5 % over); 0 when nothing was clamped. A controller whose bound is
            met up to rounding clamps by ~1e-12: worth doing, not worth reporting.
    """

    setpoint: Setpoint
    clamped: bool
    replaced: bool
    reason: str
    excess: float = 0.0


def _non_finite_fields(setpoint: Setpoint) -> list[str]:
    bad = []
    if not np.all(np.isfinite(setpoint.velocity_enu_mps)):
        bad.append(f"velocity_enu_mps {_fmt_vector(setpoint.velocity_enu_mps)}")
    if not np.all(np.isfinite(setpoint.accel_enu_mps2)):
        bad.append(f"accel_enu_mps2 {_fmt_vector(setpoint.accel_enu_mps2)}")
    if setpoint.yaw_enu_rad is not None and not math.isfinite(setpoint.yaw_enu_rad):
        bad.append(f"yaw_enu_rad {setpoint.yaw_enu_rad}")
    return bad


def _fmt_vector(values: np.ndarray) -> str:
    return "[" + ", ".join(f"{float(v):.3g}" for v in values) + "]"


def _xy_norm(x: float, y: float) -> float:
    """Norm of (x, y); inf only when the true norm overflows (hypot scales internally)."""
    return math.hypot(x, y)


def _scale_xy(x: float, y: float, bound: float) -> tuple[float, float, float]:
    """(x, y) scaled along its direction to a norm <= bound; returns (x', y', |(x, y)|).

    The caller has checked that the norm exceeds ``bound``.
    """
    m = max(abs(x), abs(y))
    ux, uy = x / m, y / m  # no overflow: |u| in [1, √2]
    n = math.hypot(ux, uy)
    scale = bound / n * _SHRINK
    sx, sy = ux * scale, uy * scale
    while _xy_norm(sx, sy) > bound:  # rounding near subnormal bounds only
        sx, sy = math.nextafter(sx, 0.0), math.nextafter(sy, 0.0)
    return sx, sy, m * n


def _clamp_xy(
    vector: np.ndarray,
    bound: float,
    what: str,
    unit: str,
    out: np.ndarray,
    reasons: list[str],
    excess: list[float],
) -> None:
    x, y = float(vector[0]), float(vector[1])
    if _xy_norm(x, y) <= bound:
        return
    sx, sy, norm = _scale_xy(x, y, bound)
    out[0], out[1] = sx, sy
    excess.append(norm / bound - 1.0)
    reasons.append(f"{what} {norm:.4g} {unit} > {bound:.4g} {unit}")


def _clamp_z(
    value: float,
    low: float,
    high: float,
    what_low: str,
    what_high: str,
    unit: str,
    out: np.ndarray,
    reasons: list[str],
    excess: list[float],
) -> None:
    if value > high:
        out[2] = high
        excess.append(value / high - 1.0)
        reasons.append(f"{what_high} {value:.4g} {unit} > {high:.4g} {unit}")
    elif value < low:
        out[2] = low
        excess.append(value / low - 1.0)
        reasons.append(f"{what_low} {-value:.4g} {unit} > {-low:.4g} {unit}")


def choke(setpoint: Setpoint, limits: VehicleLimits) -> ChokeResult:
    """Make ``setpoint`` safe to send: finite and within ``limits``.

    Args:
        setpoint: What a controller (or the runtime) wants to send, world frame (ENU).
        limits: The vehicle's declared limits.

    Returns:
        The result; ``result.setpoint is setpoint`` exactly when nothing was changed.
    """
    bad = _non_finite_fields(setpoint)
    if bad:
        return ChokeResult(
            setpoint=Setpoint.hover(),
            clamped=False,
            replaced=True,
            reason="non-finite " + ", ".join(bad) + "; replaced by hover",
        )
    reasons: list[str] = []
    excess: list[float] = []
    velocity = np.array(setpoint.velocity_enu_mps, dtype=np.float64)
    accel = np.array(setpoint.accel_enu_mps2, dtype=np.float64)
    _clamp_xy(
        setpoint.velocity_enu_mps,
        limits.max_speed_mps,
        "horizontal speed",
        "m/s",
        velocity,
        reasons,
        excess,
    )
    _clamp_z(
        float(setpoint.velocity_enu_mps[2]),
        -limits.max_descent_mps,
        limits.max_climb_mps,
        "descent",
        "climb",
        "m/s",
        velocity,
        reasons,
        excess,
    )
    _clamp_xy(
        setpoint.accel_enu_mps2,
        limits.max_accel_mps2,
        "horizontal accel",
        "m/s²",
        accel,
        reasons,
        excess,
    )
    _clamp_z(
        float(setpoint.accel_enu_mps2[2]),
        -limits.max_vertical_accel_mps2,
        limits.max_vertical_accel_mps2,
        "downward accel",
        "upward accel",
        "m/s²",
        accel,
        reasons,
        excess,
    )
    yaw = setpoint.yaw_enu_rad
    if yaw is not None and abs(yaw) > math.pi:
        wrapped = math.remainder(yaw, 2.0 * math.pi)
        reasons.append(f"yaw {yaw:.3g} rad wrapped to {wrapped:.3f} rad")
        yaw = wrapped
    if not reasons:
        return ChokeResult(setpoint=setpoint, clamped=False, replaced=False, reason="")
    return ChokeResult(
        setpoint=Setpoint(setpoint.kind, velocity, accel, yaw),
        clamped=True,
        replaced=False,
        reason="; ".join(reasons),
        excess=max(excess, default=0.0),
    )


def within_limits(setpoint: Setpoint, limits: VehicleLimits) -> bool:
    """Whether ``setpoint`` is finite and inside every bound of ``limits``.

    This is the invariant :func:`choke` guarantees for its output; tests of controllers
    and bridges can assert it on whatever they send.
    """
    if not setpoint.is_finite():
        return False
    v = setpoint.velocity_enu_mps
    a = setpoint.accel_enu_mps2
    yaw = setpoint.yaw_enu_rad
    return bool(
        _xy_norm(float(v[0]), float(v[1])) <= limits.max_speed_mps
        and -limits.max_descent_mps <= v[2] <= limits.max_climb_mps
        and _xy_norm(float(a[0]), float(a[1])) <= limits.max_accel_mps2
        and abs(a[2]) <= limits.max_vertical_accel_mps2
        and (yaw is None or abs(yaw) <= math.pi)
    )


__all__ = ["ChokeResult", "VehicleLimits", "choke", "within_limits"]
