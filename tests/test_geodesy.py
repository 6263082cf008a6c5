"""groundstation.geodesy: known offsets, both directions, and round trips (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridges.mavlink.frames import enu_to_ned, ned_to_enu, yaw_enu_to_ned
from groundstation.geodesy import (
    DEFAULT_WORLD_ORIGIN,
    FrameTransform,
    GeodesyError,
    GeodeticPoint,
    enu_to_geodetic,
    geodetic_to_enu,
    geodetic_to_ned,
    ned_to_geodetic,
    origin_placing,
)

ZURICH = GeodeticPoint(47.4, 8.5, 488.0)

latitudes = st.floats(-80.0, 80.0)
longitudes = st.floats(-179.0, 179.0)
altitudes = st.floats(-400.0, 5000.0)
origins = st.builds(GeodeticPoint, latitudes, longitudes, altitudes)
offsets_m = st.floats(-2000.0, 2000.0)
positions_m = st.tuples(offsets_m, offsets_m, st.floats(-300.0, 300.0)).map(np.array)


def nearby(origin: GeodeticPoint, east_m: float, north_m: float, up_m: float) -> GeodeticPoint:
    return enu_to_geodetic([east_m, north_m, up_m], origin)


# ---- GeodeticPoint -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("lat", "lon", "alt"),
    [
        (90.5, 0.0, 0.0),
        (-91.0, 0.0, 0.0),
        (0.0, 180.1, 0.0),
        (math.nan, 0.0, 0.0),
        (0.0, math.inf, 0.0),
        (0.0, 0.0, 2.0e5),
        (0.0, 0.0, math.nan),
    ],
)
def test_impossible_points_are_refused(lat: float, lon: float, alt: float) -> None:
    with pytest.raises(GeodesyError):
        GeodeticPoint(lat, lon, alt)


def test_a_geodesy_error_is_also_a_value_error() -> None:
    with pytest.raises(ValueError, match="latitude_deg"):
        GeodeticPoint(123.0, 0.0, 0.0)


def test_mavlink_integer_fields_round_trip() -> None:
    point = GeodeticPoint.from_mavlink(473977420, 85455940, 488123)
    assert point.latitude_deg == pytest.approx(47.397742)
    assert point.longitude_deg == pytest.approx(8.545594)
    assert point.altitude_amsl_m == pytest.approx(488.123)
    assert point.to_mavlink() == (473977420, 85455940, 488123)


# ---- known offsets -----------------------------------------------------------------


def test_a_ten_thousandth_of_a_degree_of_longitude_at_47_4_deg_is_7_5_m_east() -> None:
    east = GeodeticPoint(47.4, 8.5001, 488.0)
    e, n, u = geodetic_to_enu(east, ZURICH)
    # 0.0001° · (π/180) · N(φ) cos φ with WGS-84's prime-vertical radius N at 47.4°.
    assert e == pytest.approx(7.549, abs=0.001)
    assert abs(n) < 1e-4 and abs(u) < 1e-4


def test_a_ten_thousandth_of_a_degree_of_latitude_is_11_1_m_north() -> None:
    e, n, _ = geodetic_to_enu(GeodeticPoint(47.4001, 8.5, 488.0), ZURICH)
    assert n == pytest.approx(11.12, abs=0.01)
    assert abs(e) < 1e-4


def test_an_altitude_difference_is_up() -> None:
    assert geodetic_to_enu(GeodeticPoint(47.4, 8.5, 498.0), ZURICH) == pytest.approx(
        [0.0, 0.0, 10.0], abs=1e-6
    )
    assert geodetic_to_ned(GeodeticPoint(47.4, 8.5, 498.0), ZURICH) == pytest.approx(
        [0.0, 0.0, -10.0], abs=1e-6
    )


def test_enu_and_ned_name_the_same_place() -> None:
    a = enu_to_geodetic([3.0, 4.0, 5.0], ZURICH)
    b = ned_to_geodetic([4.0, 3.0, -5.0], ZURICH)
    assert a.latitude_deg == pytest.approx(b.latitude_deg, abs=1e-12)
    assert a.longitude_deg == pytest.approx(b.longitude_deg, abs=1e-12)
    assert a.altitude_amsl_m == pytest.approx(b.altitude_amsl_m, abs=1e-9)


def test_non_finite_positions_are_refused() -> None:
    with pytest.raises(GeodesyError, match="finite"):
        enu_to_geodetic([math.nan, 0.0, 0.0], ZURICH)
    with pytest.raises(GeodesyError, match="3 entries"):
        ned_to_geodetic([1.0, 2.0], ZURICH)


# ---- round trips -------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(origins, positions_m)
def test_enu_to_geodetic_and_back(origin: GeodeticPoint, position: np.ndarray) -> None:
    back = geodetic_to_enu(enu_to_geodetic(position, origin), origin)
    assert back == pytest.approx(position, abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(origins, positions_m)
def test_ned_to_geodetic_and_back(origin: GeodeticPoint, position: np.ndarray) -> None:
    back = geodetic_to_ned(ned_to_geodetic(position, origin), origin)
    assert back == pytest.approx(position, abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(origins, positions_m)
def test_origin_placing_puts_the_point_where_asked(
    point: GeodeticPoint, position: np.ndarray
) -> None:
    origin = origin_placing(point, position)
    assert geodetic_to_enu(point, origin) == pytest.approx(position, abs=1e-6)


# ---- FrameTransform ----------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(origins, positions_m, positions_m)
def test_the_transform_agrees_with_pymap3d_point_by_point(
    world: GeodeticPoint, ekf_offset_enu: np.ndarray, position_ned: np.ndarray
) -> None:
    ekf = nearby(world, *ekf_offset_enu)
    transform = FrameTransform(ekf, world)
    lat, lon, alt = pymap3d.ned2geodetic(
        *position_ned, ekf.latitude_deg, ekf.longitude_deg, ekf.altitude_amsl_m
    )
    expected = pymap3d.geodetic2enu(
        lat, lon, alt, world.latitude_deg, world.longitude_deg, world.altitude_amsl_m
    )
    assert transform.ned_to_world_enu(position_ned) == pytest.approx(
        np.array(expected, dtype=float), abs=1e-5
    )


@settings(max_examples=200, deadline=None)
@given(origins, positions_m, positions_m)
def test_the_transform_round_trips(
    world: GeodeticPoint, ekf_offset_enu: np.ndarray, position: np.ndarray
) -> None:
    transform = FrameTransform(nearby(world, *ekf_offset_enu), world)
    assert transform.world_enu_to_ned(transform.ned_to_world_enu(position)) == pytest.approx(
        position, abs=1e-6
    )
    assert transform.rotate_ned_to_world_enu(
        transform.rotate_world_enu_to_ned(position)
    ) == pytest.approx(position, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(origins, positions_m)
def test_the_rotation_is_a_rotation(world: GeodeticPoint, ekf_offset_enu: np.ndarray) -> None:
    r = FrameTransform(nearby(world, *ekf_offset_enu), world).rotation_ned_to_enu
    assert r @ r.T == pytest.approx(np.eye(3), abs=1e-12)
    # NED and ENU are both right-handed: a proper rotation (the axis swap is one, too).
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)


def test_vehicles_nine_metres_apart_report_zero_and_land_nine_metres_apart() -> None:
    world = DEFAULT_WORLD_ORIGIN
    homes = [nearby(world, 9.08 * i, 0.0, 0.0) for i in range(3)]
    positions = [FrameTransform(h, world).ned_to_world_enu([0.0, 0.0, 0.0]) for h in homes]
    for i, p in enumerate(positions):
        assert p == pytest.approx([9.08 * i, 0.0, 0.0], abs=1e-6)


def test_a_vehicle_at_its_own_origin_in_the_world() -> None:
    world = ZURICH
    ekf = GeodeticPoint(47.4, 8.5001, 490.0)  # 7.55 m east, 2 m higher
    transform = FrameTransform(ekf, world)
    assert transform.ned_to_world_enu([0.0, 0.0, 0.0]) == pytest.approx([7.549, 0.0, 2.0], abs=1e-3)
    # 1 m north and 3 m up of its origin, in its own NED.
    assert transform.ned_to_world_enu([1.0, 0.0, -3.0]) == pytest.approx(
        [7.549, 1.0, 5.0], abs=1e-3
    )
    assert transform.world_enu_to_ned([7.549, 1.0, 5.0]) == pytest.approx(
        [1.0, 0.0, -3.0], abs=1e-3
    )


def test_with_one_origin_the_transform_is_the_axis_swap() -> None:
    transform = FrameTransform(ZURICH, ZURICH)
    vectors = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, -6.0]])
    assert transform.rotate_world_enu_to_ned(vectors) == pytest.approx(
        enu_to_ned(vectors), abs=1e-12
    )
    assert transform.ned_to_world_enu(vectors) == pytest.approx(ned_to_enu(vectors), abs=1e-9)
    for yaw in (-3.0, -1.0, 0.0, 0.5, 2.5):
        assert transform.yaw_world_enu_to_ned(yaw) == pytest.approx(yaw_enu_to_ned(yaw), abs=1e-12)
        assert transform.yaw_ned_to_world_enu(transform.yaw_world_enu_to_ned(yaw)) == (
            pytest.approx(yaw, abs=1e-12)
        )


def test_far_apart_origins_turn_north() -> None:
    # 1° of longitude apart at 47.4°: the meridians converge by Δλ sin φ ≈ 0.736°.
    world = ZURICH
    transform = FrameTransform(GeodeticPoint(47.4, 9.5, 488.0), world)
    north_in_world = transform.rotate_ned_to_world_enu([1.0, 0.0, 0.0])
    angle_deg = math.degrees(math.atan2(-north_in_world[0], north_in_world[1]))
    assert angle_deg == pytest.approx(math.sin(math.radians(47.4)), abs=0.01)


def test_shapes_are_checked() -> None:
    transform = FrameTransform(ZURICH, ZURICH)
    with pytest.raises(GeodesyError, match="shape"):
        transform.ned_to_world_enu([1.0, 2.0])
    assert transform.ned_to_world_enu(np.zeros((4, 3))).shape == (4, 3)


def test_the_transform_is_frozen() -> None:
    transform = FrameTransform(ZURICH, ZURICH)
    with pytest.raises(AttributeError):
        transform.world_origin = DEFAULT_WORLD_ORIGIN  # type: ignore[misc]
    with pytest.raises(ValueError):
        transform.rotation_ned_to_enu[0, 0] = 2.0
