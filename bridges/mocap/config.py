"""How a mocap source is configured: a strict, frozen value (``ConfigError`` on bad input)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from bridges.mocap.transform import RigidTransform
from groundstation.errors import ConfigError

ARGUMENTS_SOURCE = "<arguments>"


def _number(value: object, key: str, *, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(ARGUMENTS_SOURCE, key, f"must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out) or out < 0.0 or (positive and out == 0.0):
        bound = "positive" if positive else "non-negative"
        raise ConfigError(ARGUMENTS_SOURCE, key, f"must be finite and {bound}, got {value!r}")
    return out


@dataclass(frozen=True, slots=True)
class MocapConfig:
    """A mocap source's mapping, frame transform, monitoring bands and tracking gates.

    Attributes:
        bodies: Rigid-body name -> vehicle id; names and vehicle ids are unique. A body
            whose name is not here is never assigned to any vehicle.
        transform: World-from-mocap transform.
        expected_rate_hz: Nominal frame rate.
        rate_band_hz: (low, high) acceptable frame rate; default ±20 % of nominal.
        max_latency_s: Capture-to-receive latency (median over the window) above which
            a warning is raised. Only frames that carry a capture time are measured.
        dropout_timeout_s: A body whose last accepted sample is older than this has
            dropped out (exposed per vehicle for the pose-loss interlock).
        window_s: Length of the rate and latency windows; also the start-up grace.
        gate_m: Innovation gate: a sample farther than ``gate_m + max_speed_mps · dt``
            from the predicted position is rejected (swapped names, flips).
        max_speed_mps: Highest plausible speed; widens the gate with the time since the
            last accepted sample (so that a body reappearing after a dropout is taken
            back only near where it could be).
        reacquire_frames: Consecutive consistent samples needed before a new or lost
            track is published.
        accel_noise_mps2: Velocity filter: white-noise acceleration scale.
        position_noise_m: Velocity filter: measurement noise.

    Raises:
        ConfigError: On an impossible value (path ``"<arguments>"``, key ``mocap.*``).
    """

    bodies: Mapping[str, str]
    transform: RigidTransform = field(default_factory=RigidTransform.identity)
    expected_rate_hz: float = 100.0
    rate_band_hz: tuple[float, float] | None = None
    max_latency_s: float = 0.03
    dropout_timeout_s: float = 0.1
    window_s: float = 1.0
    gate_m: float = 0.1
    max_speed_mps: float = 3.0
    reacquire_frames: int = 3
    accel_noise_mps2: float = 1.0
    position_noise_m: float = 0.002

    def __post_init__(self) -> None:
        if not isinstance(self.bodies, Mapping) or not self.bodies:
            raise ConfigError(ARGUMENTS_SOURCE, "mocap.bodies", "need at least one body")
        vehicles: set[str] = set()
        for name, vehicle in self.bodies.items():
            if not isinstance(name, str) or not name or not isinstance(vehicle, str) or not vehicle:
                raise ConfigError(
                    ARGUMENTS_SOURCE, "mocap.bodies", f"bad entry {name!r} -> {vehicle!r}"
                )
            if vehicle in vehicles:
                raise ConfigError(
                    ARGUMENTS_SOURCE, "mocap.bodies", f"vehicle {vehicle!r} has two bodies"
                )
            vehicles.add(vehicle)
        object.__setattr__(self, "bodies", MappingProxyType(dict(self.bodies)))
        if not isinstance(self.transform, RigidTransform):
            raise ConfigError(ARGUMENTS_SOURCE, "mocap.transform", "must be a RigidTransform")
        rate = _number(self.expected_rate_hz, "mocap.expected_rate_hz")
        if self.rate_band_hz is None:
            object.__setattr__(self, "rate_band_hz", (0.8 * rate, 1.2 * rate))
        else:
            low, high = (
                _number(v, "mocap.rate_band_hz", positive=False) for v in self.rate_band_hz
            )
            if not low < rate < high:
                raise ConfigError(
                    ARGUMENTS_SOURCE, "mocap.rate_band_hz", f"must contain {rate:g} Hz strictly"
                )
            object.__setattr__(self, "rate_band_hz", (low, high))
        for key in (
            "max_latency_s",
            "dropout_timeout_s",
            "window_s",
            "gate_m",
            "max_speed_mps",
            "accel_noise_mps2",
            "position_noise_m",
        ):
            _number(getattr(self, key), f"mocap.{key}")
        frames = self.reacquire_frames
        if isinstance(frames, bool) or not isinstance(frames, int) or not 1 <= frames <= 100:
            raise ConfigError(ARGUMENTS_SOURCE, "mocap.reacquire_frames", "must be in [1, 100]")
        if self.dropout_timeout_s * rate < 1.0:
            raise ConfigError(
                ARGUMENTS_SOURCE,
                "mocap.dropout_timeout_s",
                f"shorter than one frame at {rate:g} Hz",
            )

    @property
    def vehicle_ids(self) -> tuple[str, ...]:
        """The mapped vehicles, in mapping order."""
        return tuple(self.bodies.values())


__all__ = ["MocapConfig"]
