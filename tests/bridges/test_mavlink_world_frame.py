"""MavlinkBridge puts its vehicle in the world frame: EKF origin, world origin, sharing.

Against the fake vehicle of test_mavlink_bridge (a UDP server answering REQUEST_MESSAGE
for GPS_GLOBAL_ORIGIN with its ``origin``). Every wait polls with a deadline.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from bridges.base import Setpoint, SetpointKind
from bridges.mavlink import MavlinkBridge
from bridges.mavlink.link import HOME_MISMATCH_TOLERANCE_M
from groundstation.geodesy import (
    DEFAULT_WORLD_ORIGIN,
    FrameTransform,
    GeodeticPoint,
    enu_to_geodetic,
    geodetic_to_enu,
    ned_to_geodetic,
)
from tests.bridges.test_mavlink_bridge import FakeVehicle, make_bridge, wait_until

WORLD = DEFAULT_WORLD_ORIGIN
WIRE_M = 0.02
"""GPS_GLOBAL_ORIGIN carries 1e-7 degrees (1.1 cm) and millimetres."""


def place(
    east_m: float, north_m: float, up_m: float, origin: GeodeticPoint = WORLD
) -> GeodeticPoint:
    """The place at that ENU position, as the wire can carry it."""
    return GeodeticPoint.from_mavlink(
        *enu_to_geodetic([east_m, north_m, up_m], origin).to_mavlink()
    )


NINE_EAST = place(9.08, 0.0, 0.0)


@pytest.fixture
def fake() -> Iterator[FakeVehicle]:
    vehicle = FakeVehicle(origin=NINE_EAST)
    yield vehicle
    vehicle.close()


def _pose_enu(bridge: MavlinkBridge) -> np.ndarray:
    wait_until(lambda: bridge.telemetry().pose is not None, 3.0, "a pose")
    pose = bridge.telemetry().pose
    assert pose is not None
    return np.asarray(pose.position_enu_m)


def test_a_vehicle_about_its_own_origin_is_placed_in_the_world(fake: FakeVehicle) -> None:
    with make_bridge(fake) as bridge:
        bridge.connect(3.0)
        wait_until(lambda: bridge.telemetry().frame_known, 3.0, "the frame")
        fake.local_position(1.0, 0.0, -2.0, 0.5, 0.0, -1.0)  # 1 m north, 2 m up, of its origin
        position = _pose_enu(bridge)
        telemetry = bridge.telemetry()
    np.testing.assert_allclose(position, [9.08, 1.0, 2.0], atol=WIRE_M)
    assert telemetry.pose is not None
    np.testing.assert_allclose(telemetry.pose.velocity_enu_mps, [0.0, 0.5, 1.0], atol=1e-5)
    assert telemetry.ekf_origin == NINE_EAST


def test_no_pose_while_the_vehicle_has_no_origin(fake: FakeVehicle) -> None:
    fake.origin = None
    with make_bridge(fake) as bridge:
        bridge.connect(3.0)
        wait_until(lambda: len(fake.commands(512)) >= 2, 3.0, "two origin requests")
        fake.local_position(1.0, 2.0, -3.0)
        wait_until(lambda: bridge.stats().poses_withheld >= 1, 2.0, "the pose to be withheld")
        telemetry = bridge.telemetry()
        assert telemetry.pose is None and not telemetry.frame_known
        assert "no EKF origin (GPS_GLOBAL_ORIGIN)" in telemetry.not_ready
        assert {int(m.param1) for m in fake.commands(512)} == {49}  # only the origin yet
        # The vehicle's EKF sets its origin (as ArduCopter does from its GPS at ~19 s).
        fake.origin = NINE_EAST
        wait_until(lambda: bridge.telemetry().frame_known, 3.0, "the frame")
        fake.local_position(0.0, 0.0, 0.0)
        np.testing.assert_allclose(_pose_enu(bridge), [9.08, 0.0, 0.0], atol=WIRE_M)
        # Never shared: the bridge was not told it may (share_origin defaults to False).
        assert not fake.messages("SET_GPS_GLOBAL_ORIGIN")


def test_no_pose_until_the_world_origin_is_known(fake: FakeVehicle) -> None:
    with make_bridge(fake, world_origin=None) as bridge:
        bridge.connect(3.0)
        wait_until(lambda: bridge.telemetry().ekf_origin is not None, 3.0, "the EKF origin")
        fake.local_position(0.0, 0.0, 0.0)
        wait_until(lambda: bridge.stats().poses_withheld >= 1, 2.0, "the pose to be withheld")
        telemetry = bridge.telemetry()
        assert telemetry.pose is None and not telemetry.frame_known
        assert "world origin not known yet" in telemetry.not_ready
        # The anchor case: the world origin that puts this EKF origin at (2, 3).
        bridge.use_world_frame(place(-2.0, -3.0, 0.0, NINE_EAST))
        bridge.use_world_frame(place(-2.0, -3.0, 0.0, NINE_EAST))  # idempotent
        wait_until(lambda: bridge.telemetry().frame_known, 2.0, "the frame")
        fake.local_position(0.0, 0.0, 0.0)
        np.testing.assert_allclose(_pose_enu(bridge), [2.0, 3.0, 0.0], atol=WIRE_M)


def test_an_origin_that_moves_moves_the_conversion(fake: FakeVehicle) -> None:
    with make_bridge(fake) as bridge:
        bridge.connect(3.0)
        wait_until(lambda: bridge.telemetry().frame_known, 3.0, "the frame")
        # PX4 takes a SET_GPS_GLOBAL_ORIGIN from anyone and says so: its frame moved.
        fake.origin = place(0.0, 20.0, 0.0)
        fake.send_origin()
        wait_until(lambda: bridge.telemetry().ekf_origin == fake.origin, 2.0, "the new EKF origin")
        fake.local_position(-20.0, 0.0, 0.0)
        np.testing.assert_allclose(_pose_enu(bridge), [0.0, 0.0, 0.0], atol=WIRE_M)


def test_setpoints_go_out_in_the_vehicles_own_ned() -> None:
    far = GeodeticPoint(WORLD.latitude_deg, WORLD.longitude_deg + 0.5, WORLD.altitude_amsl_m)
    vehicle = FakeVehicle(origin=far)
    try:
        with make_bridge(vehicle) as bridge:
            bridge.connect(3.0)
            wait_until(lambda: bridge.telemetry().frame_known, 3.0, "the frame")
            bridge.send_setpoint(
                Setpoint(SetpointKind.VELOCITY, np.array([0.0, 1.0, 0.0]), np.zeros(3))
            )
            wait_until(lambda: vehicle.messages("SET_POSITION_TARGET_LOCAL_NED"), 2.0, "a setpoint")
            bridge.stop_setpoints()
        _, msg, _ = vehicle.messages("SET_POSITION_TARGET_LOCAL_NED")[-1]
    finally:
        vehicle.close()
    expected = FrameTransform(far, WORLD).rotate_world_enu_to_ned([0.0, 1.0, 0.0])
    np.testing.assert_allclose([msg.vx, msg.vy, msg.vz], expected, atol=1e-6)  # float32
    assert abs(msg.vy) > 1e-3  # not the plain axis swap: 0.29° turned at 44 km


def test_share_origin_gives_a_vehicle_without_one_the_worlds(fake: FakeVehicle) -> None:
    fake.origin = None
    with make_bridge(fake, share_origin=True) as bridge:
        bridge.connect(3.0)
        wait_until(lambda: fake.messages("SET_GPS_GLOBAL_ORIGIN"), 4.0, "the shared origin")
        _, sent, _ = fake.messages("SET_GPS_GLOBAL_ORIGIN")[0]
        assert (sent.latitude, sent.longitude, sent.altitude) == WORLD.to_mavlink()
        assert sent.target_system == 1
        # ArduCopter takes it and says so at once.
        fake.origin = GeodeticPoint.from_mavlink(sent.latitude, sent.longitude, sent.altitude)
        fake.send_origin()
        wait_until(lambda: bridge.telemetry().frame_known, 4.0, "the frame")
        shared = bridge.stats().origins_shared
        fake.local_position(2.0, 1.0, 0.0)
        np.testing.assert_allclose(_pose_enu(bridge), [1.0, 2.0, 0.0], atol=WIRE_M)
    assert shared == len(fake.messages("SET_GPS_GLOBAL_ORIGIN")) >= 1


def test_a_shared_origin_has_the_altitude_of_the_vehicles_gps(fake: FakeVehicle) -> None:
    fake.origin = None
    with make_bridge(fake, share_origin=True) as bridge:
        bridge.connect(3.0)
        # A 3D fix at 590.5 m: ArduCopter takes the origin's altitude for its own z = 0.
        fake.send(fake.tx.gps_raw_int_encode(0, 3, 0, 0, 590_500, 65535, 65535, 0, 0, 10))
        wait_until(lambda: fake.messages("SET_GPS_GLOBAL_ORIGIN"), 4.0, "the shared origin")
    _, sent, _ = fake.messages("SET_GPS_GLOBAL_ORIGIN")[0]
    assert (sent.latitude, sent.longitude) == WORLD.to_mavlink()[:2]
    assert sent.altitude == 590_500


def test_a_vehicle_with_an_old_origin_keeps_it(fake: FakeVehicle) -> None:
    # Booted long ago, 300 m away: it has an origin, so nothing is shared; it is converted.
    old = place(-300.0, 150.0, 12.0)
    fake.origin = old
    with make_bridge(fake, share_origin=True) as bridge:
        bridge.connect(3.0)
        wait_until(lambda: bridge.telemetry().frame_known, 3.0, "the frame")
        fake.local_position(-150.0, 300.0, 12.0)  # (north, east, down) from that origin
        position = _pose_enu(bridge)
        wait_until(lambda: len(fake.commands(512)) >= 3, 4.0, "more requests")
    # Where (-150, 300, 12) from that origin is, by the geodesy (9 mm of it is curvature).
    expected = geodetic_to_enu(ned_to_geodetic([-150.0, 300.0, 12.0], old), WORLD)
    np.testing.assert_allclose(position, expected, atol=1e-4)
    np.testing.assert_allclose(position, [0.0, 0.0, 0.0], atol=WIRE_M + 0.009)
    assert not fake.messages("SET_GPS_GLOBAL_ORIGIN")


def _home_position(fake: FakeVehicle, home: GeodeticPoint, local_ned: np.ndarray) -> None:
    lat, lon, alt = home.to_mavlink()
    x, y, z = (float(c) for c in local_ned)
    fake.send(fake.tx.home_position_encode(lat, lon, alt, x, y, z, [1.0, 0.0, 0.0, 0.0], 0, 0, 0))


def test_home_position_gives_the_home_in_the_world_and_checks_the_origin(
    fake: FakeVehicle,
) -> None:
    home = place(9.0, 0.5, 0.0)
    transform = FrameTransform(NINE_EAST, WORLD)
    local = transform.world_enu_to_ned(geodetic_to_enu(home, WORLD))
    with make_bridge(fake) as bridge:
        bridge.connect(3.0)
        wait_until(lambda: bridge.telemetry().frame_known, 3.0, "the frame")
        wait_until(lambda: 242 in {int(m.param1) for m in fake.commands(512)}, 2.0, "asked")
        _home_position(fake, home, local)
        wait_until(lambda: bridge.telemetry().home_enu_m is not None, 2.0, "the home")
        telemetry = bridge.telemetry()
        assert telemetry.home_enu_m is not None
        np.testing.assert_allclose(telemetry.home_enu_m, [9.0, 0.5, 0.0], atol=WIRE_M)
        assert bridge.stats().home_mismatch_m == pytest.approx(0.0, abs=1e-3)  # one origin
        # The frame moved (say another station shared an origin 5 m north) and the
        # vehicle's home in it says so before GPS_GLOBAL_ORIGIN has come.
        fake.origin = place(9.08, 5.0, 0.0)
        moved = local + np.array([-5.0, 0.0, 0.0])
        _home_position(fake, home, moved)
        wait_until(lambda: bridge.stats().frame_mismatches == 1, 2.0, "the mismatch")
        mismatch = bridge.stats().home_mismatch_m
        assert mismatch is not None and mismatch > HOME_MISMATCH_TOLERANCE_M
        # It asks for the origin again, and takes the new one.
        wait_until(lambda: bridge.telemetry().ekf_origin == fake.origin, 3.0, "the origin, again")
        wait_until(lambda: bridge.telemetry().frame_known, 2.0, "the frame, again")
        fake.local_position(*moved)
        np.testing.assert_allclose(_pose_enu(bridge), [9.0, 0.5, 0.0], atol=WIRE_M)


def test_the_world_origin_is_not_a_place_until_it_is_valid() -> None:
    with pytest.raises(ValueError):
        GeodeticPoint(math.nan, 0.0, 0.0)


def test_a_home_position_that_disagrees_with_itself_is_not_a_moved_frame(
    fake: FakeVehicle,
) -> None:
    # A firmware that leaves HOME_POSITION's x, y, z at 0 although its home lies 5 m from
    # its EKF origin: one mismatch, the same origin again, and then no more flicker.
    home = place(9.08, 5.0, 0.0)
    with make_bridge(fake) as bridge:
        bridge.connect(3.0)
        wait_until(lambda: bridge.telemetry().frame_known, 3.0, "the frame")
        _home_position(fake, home, np.zeros(3))
        wait_until(lambda: bridge.stats().frame_mismatches == 1, 2.0, "the mismatch")
        wait_until(lambda: bridge.telemetry().frame_known, 3.0, "the same origin again")
        _home_position(fake, home, np.zeros(3))
        wait_until(lambda: bridge.telemetry().home_enu_m is not None, 2.0, "the home")
        fake.local_position(0.0, 0.0, 0.0)
        np.testing.assert_allclose(_pose_enu(bridge), [9.08, 0.0, 0.0], atol=WIRE_M)
        assert bridge.telemetry().frame_known
        assert bridge.stats().frame_mismatches == 1
