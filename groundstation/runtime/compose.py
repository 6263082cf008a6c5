"""Build a mission's bridges: the one place that knows which bridge class a vehicle uses."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal, cast

from bridges.base import VehicleBridge
from groundstation.missions import Mission


def make_bridges(
    mission: Mission, *, clock: Callable[[], float] = time.monotonic
) -> dict[str, VehicleBridge]:
    """One unconnected bridge per mission vehicle, keyed by vehicle id."""
    from bridges.mavlink.bridge import MavlinkBridge  # pymavlink only when flying

    out: dict[str, VehicleBridge] = {}
    link_timeout = min(mission.interlocks.link_timeout_s, 1.5)
    for spec in mission.vehicles:
        if spec.bridge != "mavlink":  # pragma: no cover - the loader refuses others
            raise ValueError(f"{spec.vehicle_id}: no bridge of kind {spec.bridge!r}")
        out[spec.vehicle_id] = MavlinkBridge(
            spec.vehicle_id,
            spec.address,
            target_system=spec.sysid,
            autopilot=cast(Literal["ardupilot", "px4"], spec.autopilot),
            setpoint_rate_hz=mission.settings.setpoint_rate_hz,
            pose_rate_hz=30.0,  # 3 poses a control period; 50 Hz measured slower (GIL)
            link_timeout_s=link_timeout,
            signing_key=mission.signing_key,
            clock=clock,
        )
    return out


__all__ = ["make_bridges"]
