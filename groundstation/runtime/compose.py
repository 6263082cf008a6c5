"""Build a mission's bridges and pose source: the one place that knows which classes a
mission's vehicles and mocap system use."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

from bridges.base import BridgeError, VehicleBridge
from bridges.kinds import BridgeSettings, bridge_kind
from groundstation.geodesy import DEFAULT_WORLD_ORIGIN, GeodeticPoint, origin_placing
from groundstation.missions import Mission

if TYPE_CHECKING:
    from bridges.mocap.source import MocapSnapshot, MocapSource


def obstacle_body_id(body: str) -> str:
    """The mocap source's id of a tracked obstacle's rigid body."""
    return f"obstacle:{body}"


def known_world_origin(mission: Mission) -> GeodeticPoint | None:
    """The world origin the mission fixes before anything connects: its ``origin_lla``;
    under mocap that or :data:`DEFAULT_WORLD_ORIGIN` (the mocap frame is the world, the
    origin only what vehicles without one are given). None: an anchor vehicle sets it."""
    if mission.world.origin is not None:
        return mission.world.origin
    if mission.settings.pose_source == "mocap":
        return DEFAULT_WORLD_ORIGIN
    return None


def world_origin_from_anchor(mission: Mission, anchor_ekf_origin: GeodeticPoint) -> GeodeticPoint:
    """The world origin that puts the anchor vehicle's EKF origin at its ``start_m`` (and
    z = 0 at that origin's altitude).

    Raises:
        ValueError: The mission has no anchor vehicle.
    """
    anchor = mission.world.anchor
    spec = next((v for v in mission.vehicles if v.vehicle_id == anchor), None)
    if spec is None:
        raise ValueError(f"mission {mission.settings.name!r} has no anchor vehicle")
    x, y = (float(c) for c in spec.start_enu_m)
    return origin_placing(anchor_ekf_origin, [x, y, 0.0])


def make_bridges(
    mission: Mission, *, clock: Callable[[], float] = time.monotonic
) -> dict[str, VehicleBridge]:
    """One unconnected bridge per mission vehicle, keyed by vehicle id.

    MAVLink bridges get the world origin when the mission fixes it
    (:func:`known_world_origin`); with an anchor vehicle the station gives it to them
    once the anchor has reported its EKF origin.
    """
    out: dict[str, VehicleBridge] = {}
    world_origin = known_world_origin(mission)
    link_timeout = min(mission.interlocks.link_timeout_s, 1.5)
    for spec in mission.vehicles:
        settings = BridgeSettings(
            vehicle_id=spec.vehicle_id,
            address=spec.address,
            sysid=spec.sysid,
            autopilot=spec.autopilot,
            setpoint_rate_hz=mission.settings.setpoint_rate_hz,
            link_timeout_s=link_timeout,
            clock=clock,
            signing_key=mission.signing_key,
            install_signing=mission.signing_install,
            world_origin=world_origin,
            share_origin=mission.world.share_origin,
        )
        out[spec.vehicle_id] = bridge_kind(spec.bridge).build(settings)
    return out


def make_pose_source(
    mission: Mission,
    bridges: Mapping[str, VehicleBridge],
    *,
    clock: Callable[[], float] = time.monotonic,
) -> MocapSource | None:
    """The mission's mocap source (not started), or None when poses come from the
    vehicles' own telemetry. With ``forward_to_vehicles`` every published pose is sent
    to its vehicle's estimator from the mocap thread."""
    settings = mission.mocap
    if mission.settings.pose_source != "mocap" or settings is None:
        return None
    from bridges.mocap.config import MocapConfig
    from bridges.mocap.source import MocapSource
    from bridges.mocap.transform import RigidTransform

    bodies = {v.body: v.vehicle_id for v in mission.vehicles}
    bodies.update({t.body: obstacle_body_id(t.body) for t in mission.tracked_obstacles})
    config = MocapConfig(
        bodies=bodies,
        transform=RigidTransform.from_yaw(
            math.radians(settings.rotation_yaw_deg), settings.translation_m
        ),
        expected_rate_hz=settings.rate_hz,
        max_latency_s=settings.max_latency_s,
        dropout_timeout_s=settings.dropout_timeout_s,
    )
    vehicles = {v.vehicle_id: bridges[v.vehicle_id] for v in mission.vehicles}
    last: dict[str, float] = {}

    def forward(snapshot: MocapSnapshot) -> None:
        for vid, pose in snapshot.poses.items():
            bridge = vehicles.get(vid)
            if bridge is None or last.get(vid) == pose.time_s:
                continue  # an obstacle's body, or nothing new for this vehicle
            last[vid] = pose.time_s
            try:
                bridge.forward_pose(pose)
            except (BridgeError, ValueError):  # a lost link: the interlocks see to it
                continue

    on_publish = forward if settings.forward_to_vehicles else None
    if settings.system == "sim":
        host, port = settings.address.rsplit(":", 1)
        return MocapSource.from_sim_stream(
            (host, int(port)), config, clock=clock, on_publish=on_publish
        )
    return MocapSource.from_motioncapture(
        settings.system,
        config,
        options={"hostname": settings.address},
        clock=clock,
        on_publish=on_publish,
    )


__all__ = [
    "known_world_origin",
    "make_bridges",
    "make_pose_source",
    "obstacle_body_id",
    "world_origin_from_anchor",
]
