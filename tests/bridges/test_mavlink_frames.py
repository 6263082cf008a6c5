"""ENU ↔ NED conversion (bridges.mavlink.frames) and the wire fields built on it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bridges.base import Pose, Setpoint, SetpointKind
from bridges.mavlink import codec
from bridges.mavlink.frames import (
    enu_to_ned,
    ned_to_enu,
    wrap_angle,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from bridges.mavlink.modes import decode_mode, mode_request, px4_custom_mode, px4_split
from groundstation.geodesy import (
    DEFAULT_WORLD_ORIGIN,
    FrameTransform,
    GeodeticPoint,
    enu_to_geodetic,
    geodetic_to_enu,
)

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
angles = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False, allow_infinity=False)


def _angle_gap(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2.0 * math.pi))


# ---- vectors ------------------------------------------------------------------------


def test_enu_to_ned_swaps_east_north_and_flips_up() -> None:
    # 1 m east, 2 m north, 3 m up is 2 m north, 1 m east, 3 m up (z down: -3).
    np.testing.assert_array_equal(enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])


def test_ned_to_enu_swaps_north_east_and_flips_down() -> None:
    np.testing.assert_array_equal(ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])


def test_unit_axes_map_to_the_right_axes() -> None:
    east, north, up = np.eye(3)
    np.testing.assert_array_equal(enu_to_ned(east), [0.0, 1.0, 0.0])  # east is NED y
    np.testing.assert_array_equal(enu_to_ned(north), [1.0, 0.0, 0.0])  # north is NED x
    np.testing.assert_array_equal(enu_to_ned(up), [0.0, 0.0, -1.0])  # up is −down


def test_stacks_of_vectors_convert_row_by_row() -> None:
    enu = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    ned = enu_to_ned(enu)
    assert ned.shape == (2, 3)
    np.testing.assert_array_equal(ned, [[2.0, 1.0, -3.0], [5.0, -4.0, 6.0]])
    np.testing.assert_array_equal(ned_to_enu(ned), enu)
    assert enu_to_ned(np.zeros((0, 3))).shape == (0, 3)


def test_conversion_returns_a_new_array() -> None:
    enu = np.array([1.0, 2.0, 3.0])
    ned = enu_to_ned(enu)
    ned[0] = 99.0
    np.testing.assert_array_equal(enu, [1.0, 2.0, 3.0])


def test_a_non_finite_component_stays_in_its_own_component() -> None:
    ned = enu_to_ned([math.inf, 1.0, 2.0])
    np.testing.assert_array_equal(ned, [1.0, math.inf, -2.0])


@pytest.mark.parametrize("shape", [(2,), (4,), (3, 2), (2, 3, 3), ()])
def test_wrong_shapes_are_refused(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="shape"):
        enu_to_ned(np.zeros(shape))
    with pytest.raises(ValueError, match="shape"):
        ned_to_enu(np.zeros(shape))


@given(arrays(np.float64, st.tuples(st.integers(0, 5), st.just(3)), elements=finite))
def test_round_trip_enu_ned_enu_is_exact(enu: np.ndarray) -> None:
    np.testing.assert_array_equal(ned_to_enu(enu_to_ned(enu)), enu)
    np.testing.assert_array_equal(enu_to_ned(ned_to_enu(enu)), enu)


@given(arrays(np.float64, (3,), elements=finite), arrays(np.float64, (3,), elements=finite))
def test_conversion_preserves_lengths_and_handedness(a: np.ndarray, b: np.ndarray) -> None:
    # ENU and NED are both right-handed: the map is a rotation (π about the north-east
    # diagonal), so it keeps dot products and commutes with the cross product.
    ma, mb = enu_to_ned(a), enu_to_ned(b)
    assert np.dot(ma, mb) == pytest.approx(np.dot(a, b), rel=1e-12, abs=1e-6)
    np.testing.assert_allclose(np.cross(ma, mb), enu_to_ned(np.cross(a, b)), rtol=1e-9, atol=1e-3)
    assert np.linalg.det(np.stack([enu_to_ned(e) for e in np.eye(3)])) == pytest.approx(1.0)


# ---- yaw -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("yaw_enu", "yaw_ned"),
    [
        (0.0, math.pi / 2),  # facing east: NED heading 90°
        (math.pi / 2, 0.0),  # facing north: heading 0
        (math.pi, -math.pi / 2),  # facing west: heading 270° = −90°
        (-math.pi / 2, -math.pi),  # facing south: heading 180°, wrapped to −π
        (math.pi / 4, math.pi / 4),  # north-east is the fixed direction
    ],
)
def test_yaw_known_headings(yaw_enu: float, yaw_ned: float) -> None:
    assert yaw_enu_to_ned(yaw_enu) == pytest.approx(yaw_ned, abs=1e-12)
    assert _angle_gap(yaw_ned_to_enu(yaw_ned), yaw_enu) < 1e-12


@given(angles)
def test_yaw_round_trip_and_range(yaw_enu: float) -> None:
    yaw_ned = yaw_enu_to_ned(yaw_enu)
    assert -math.pi <= yaw_ned < math.pi
    back = yaw_ned_to_enu(yaw_ned)
    assert -math.pi <= back < math.pi
    assert _angle_gap(back, yaw_enu) < 1e-9


@given(angles)
def test_yaw_matches_the_vector_conversion_of_the_heading(yaw_enu: float) -> None:
    heading_enu = np.array([math.cos(yaw_enu), math.sin(yaw_enu), 0.0])
    heading_ned = enu_to_ned(heading_enu)
    # NED yaw: atan2(east, north) = atan2(y_ned, x_ned).
    assert _angle_gap(math.atan2(heading_ned[1], heading_ned[0]), yaw_enu_to_ned(yaw_enu)) < 1e-9


def test_wrap_angle_range() -> None:
    assert wrap_angle(math.pi) == -math.pi
    assert wrap_angle(-math.pi) == -math.pi
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(math.nextafter(math.pi, 0.0)) < math.pi


# ---- wire fields -----------------------------------------------------------------------


def test_velocity_setpoint_fields() -> None:
    wire = codec.setpoint_to_wire(
        Setpoint(SetpointKind.VELOCITY, np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0]))
    )
    assert wire.type_mask == 3527
    assert wire.velocity_ned_mps == (2.0, 1.0, -3.0)
    assert wire.accel_ned_mps2 == (0.0, 0.0, 0.0)  # ignored: not sent
    assert wire.yaw_ned_rad == 0.0


def test_accel_and_velocity_accel_setpoint_fields() -> None:
    accel = codec.setpoint_to_wire(
        Setpoint(SetpointKind.ACCEL, np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3]))
    )
    assert accel.type_mask == 3135
    assert accel.velocity_ned_mps == (0.0, 0.0, 0.0)
    assert accel.accel_ned_mps2 == (0.2, 0.1, -0.3)
    both = codec.setpoint_to_wire(
        Setpoint(SetpointKind.VELOCITY_ACCEL, np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3]))
    )
    assert both.type_mask == 3079
    assert both.velocity_ned_mps == (2.0, 1.0, -3.0)
    assert both.accel_ned_mps2 == (0.2, 0.1, -0.3)


def test_yaw_clears_the_ignore_yaw_bit() -> None:
    wire = codec.setpoint_to_wire(
        Setpoint(SetpointKind.VELOCITY, np.zeros(3), np.zeros(3), yaw_enu_rad=0.0)
    )
    assert wire.type_mask == 3527 & ~1024
    assert wire.yaw_ned_rad == pytest.approx(math.pi / 2)


@pytest.mark.parametrize(
    ("velocity", "accel", "yaw"),
    [
        ([math.nan, 0.0, 0.0], [0.0, 0.0, 0.0], None),
        ([0.0, 0.0, 0.0], [0.0, -math.inf, 0.0], None),
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], math.nan),
        ([1e39, 0.0, 0.0], [0.0, 0.0, 0.0], None),  # finite, but not a float32
    ],
)
def test_unsendable_setpoints_raise(
    velocity: list[float], accel: list[float], yaw: float | None
) -> None:
    setpoint = Setpoint(SetpointKind.VELOCITY_ACCEL, np.array(velocity), np.array(accel), yaw)
    with pytest.raises(ValueError):
        codec.setpoint_to_wire(setpoint)


def test_local_position_ned_becomes_an_enu_pose() -> None:
    same = FrameTransform(DEFAULT_WORLD_ORIGIN, DEFAULT_WORLD_ORIGIN)
    pose = codec.pose_from_local_position_ned(
        1.0, 2.0, -3.0, 0.1, 0.2, -0.3, time_s=7.0, transform=same
    )
    assert pose is not None
    np.testing.assert_allclose(pose.position_enu_m, [2.0, 1.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(pose.velocity_enu_mps, [0.2, 0.1, 0.3], atol=1e-12)
    assert pose.time_s == 7.0
    assert pose.source == "mavlink"


def test_local_position_ned_is_about_the_vehicles_own_origin() -> None:
    # An EKF origin 9.08 m east of the world origin: (0, 0, 0) of the vehicle is there.
    ekf = enu_to_geodetic([9.08, 0.0, 0.0], DEFAULT_WORLD_ORIGIN)
    transform = FrameTransform(ekf, DEFAULT_WORLD_ORIGIN)
    pose = codec.pose_from_local_position_ned(
        1.0, 0.0, -2.0, 0.0, 1.0, 0.0, time_s=0.0, transform=transform
    )
    assert pose is not None
    np.testing.assert_allclose(pose.position_enu_m, [9.08, 1.0, 2.0], atol=1e-5)
    np.testing.assert_allclose(pose.velocity_enu_mps, [1.0, 0.0, 0.0], atol=1e-5)


def test_setpoints_are_rotated_into_the_vehicles_own_north() -> None:
    # One degree of longitude east at -35.4°: the vehicle's north is turned by
    # δ = Δλ sin φ ≈ -0.58° about up (counter-clockwise positive) against the world's, so
    # the world's north lies at a bearing of δ (clockwise positive) in the vehicle's NED.
    ekf = GeodeticPoint(
        DEFAULT_WORLD_ORIGIN.latitude_deg,
        DEFAULT_WORLD_ORIGIN.longitude_deg + 1.0,
        DEFAULT_WORLD_ORIGIN.altitude_amsl_m,
    )
    transform = FrameTransform(ekf, DEFAULT_WORLD_ORIGIN)
    setpoint = Setpoint(
        SetpointKind.VELOCITY_ACCEL, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0, 0])
    )
    plain = codec.setpoint_to_wire(setpoint)
    turned = codec.setpoint_to_wire(setpoint, transform)
    assert plain.velocity_ned_mps == pytest.approx((1.0, 0.0, 0.0))
    north, east, _ = turned.velocity_ned_mps
    angle_deg = math.degrees(math.atan2(east, north))
    expected = math.sin(math.radians(DEFAULT_WORLD_ORIGIN.latitude_deg))  # degrees
    assert angle_deg == pytest.approx(expected, abs=0.01)
    assert math.hypot(north, east) == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(
        turned.accel_ned_mps2, transform.rotate_world_enu_to_ned([1.0, 0.0, 0.0]), atol=1e-12
    )


def test_a_home_position_agrees_with_its_own_origin() -> None:
    ekf = enu_to_geodetic([20.0, 0.0, 0.0], DEFAULT_WORLD_ORIGIN)
    transform = FrameTransform(ekf, DEFAULT_WORLD_ORIGIN)
    home = enu_to_geodetic([5.0, 3.0, 0.0], DEFAULT_WORLD_ORIGIN)
    local = tuple(
        float(c) for c in transform.world_enu_to_ned(geodetic_to_enu(home, DEFAULT_WORLD_ORIGIN))
    )
    assert codec.home_mismatch_m(home, local, transform) == pytest.approx(0.0, abs=1e-6)
    shifted = (local[0] + 3.0, local[1] + 4.0, local[2])
    assert codec.home_mismatch_m(home, shifted, transform) == pytest.approx(5.0, abs=1e-6)
    assert codec.home_mismatch_m(home, (math.nan, 0.0, 0.0), transform) == math.inf


def test_geodetic_wire_fields() -> None:
    assert codec.geodetic_from_wire(0, 0, 0) is None  # "no origin"
    assert codec.geodetic_from_wire(950_000_000, 0, 0) is None  # 95°: no place
    point = codec.geodetic_from_wire(-353632610, 1491652299, 584090)
    assert point is not None
    assert (point.latitude_deg, point.longitude_deg, point.altitude_amsl_m) == pytest.approx(
        (-35.363261, 149.1652299, 584.09), abs=1e-9
    )
    assert point.to_mavlink() == (-353632610, 1491652299, 584090)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("index", range(6))
def test_non_finite_local_position_is_rejected(bad: float, index: int) -> None:
    fields = [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]
    fields[index] = bad
    same = FrameTransform(DEFAULT_WORLD_ORIGIN, DEFAULT_WORLD_ORIGIN)
    assert codec.pose_from_local_position_ned(*fields, time_s=0.0, transform=same) is None


def test_vision_fields_are_ned_with_yaw() -> None:
    pose = Pose(np.array([1.0, 2.0, 3.0]), np.zeros(3), time_s=1.5, yaw_enu_rad=math.pi / 2)
    usec, position, yaw = codec.vision_fields(pose)
    assert usec == 1_500_000
    assert position == (2.0, 1.0, -3.0)
    assert yaw == pytest.approx(0.0)
    _, _, no_yaw = codec.vision_fields(Pose(np.zeros(3), np.zeros(3), time_s=0.0))
    assert no_yaw == 0.0
    with pytest.raises(ValueError):
        codec.vision_fields(Pose(np.array([math.nan, 0.0, 0.0]), np.zeros(3), time_s=0.0))


def test_status_fields() -> None:
    assert codec.ekf_ready(0x1F | 0x20)
    assert not codec.ekf_ready(0x0F)  # relative position only
    assert not codec.ekf_ready(0x1F | 0x80)  # constant-position mode
    assert codec.battery_fraction(-1) is None
    assert codec.battery_fraction(55) == pytest.approx(0.55)
    assert codec.battery_fraction(120) == 1.0
    assert codec.sys_status_voltage(0xFFFF) is None
    assert codec.sys_status_voltage(12600) == pytest.approx(12.6)
    cells = [4200, 4100, 4000] + [0xFFFF] * 7
    assert codec.battery_status_voltage(cells, [0, 0, 0, 0]) == pytest.approx(12.3)
    assert codec.battery_status_voltage([0xFFFF] * 10, [0] * 4) is None
    assert codec.landed_from_state(0) is None
    assert codec.landed_from_state(1) is True
    assert codec.landed_from_state(2) is False


# ---- modes ---------------------------------------------------------------------------


def test_arducopter_modes() -> None:
    from bridges.base import FlightMode

    assert decode_mode("ardupilot", 4) == (FlightMode.GUIDED, "GUIDED")
    assert decode_mode("ardupilot", 17) == (FlightMode.HOLD, "BRAKE")
    assert decode_mode("ardupilot", 9) == (FlightMode.LAND, "LAND")
    assert decode_mode("ardupilot", 0) == (FlightMode.OTHER, "STABILIZE")
    assert decode_mode("ardupilot", 99) == (FlightMode.OTHER, "MODE_99")
    hold = mode_request("ardupilot", FlightMode.HOLD)
    assert (hold.param1, hold.param2, hold.custom_mode) == (1.0, 17.0, 17)
    with pytest.raises(ValueError):
        mode_request("ardupilot", FlightMode.OTHER)


def test_px4_modes_are_packed_the_px4_way() -> None:
    from bridges.base import FlightMode

    # union px4_custom_mode { uint16 reserved; uint8 main_mode; uint8 sub_mode; }
    assert px4_custom_mode(6) == 0x0006_0000
    assert px4_custom_mode(4, 3) == 0x0304_0000
    assert px4_split(0x0604_0000) == (4, 6)
    assert decode_mode("px4", 0x0006_0000) == (FlightMode.GUIDED, "OFFBOARD")
    assert decode_mode("px4", 0x0304_0000) == (FlightMode.HOLD, "AUTO.LOITER")
    assert decode_mode("px4", 0x0604_0000) == (FlightMode.LAND, "AUTO.LAND")
    assert decode_mode("px4", 0x0003_0000) == (FlightMode.OTHER, "POSCTL")
    offboard = mode_request("px4", FlightMode.GUIDED)
    assert (offboard.param1, offboard.param2, offboard.param3) == (1.0, 6.0, 0.0)
    land = mode_request("px4", FlightMode.LAND)
    assert (land.param2, land.param3) == (4.0, 6.0)
    assert land.matches("px4", 0x0604_0000)
    assert not land.matches("px4", 0x0304_0000)
