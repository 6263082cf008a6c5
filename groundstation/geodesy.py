"""Geodetic points and the one world frame: every conversion by pymap3d.

The station flies every vehicle in one world frame: ENU (x east, y north, z up,
metres) about a geodetic *world origin*. Each MAVLink autopilot reports its position
as NED about its own *EKF origin* (ArduCopter sets it from its own GPS some 19 s after
boot, PX4 at its home), so a bridge needs, per vehicle, the map between that NED frame
and the world ENU frame: :class:`FrameTransform`.

Both frames are tangent planes of the WGS-84 ellipsoid, so the map between them is
rigid (a rotation and a translation) and exact, not an approximation: it is built once
per pair of origins with pymap3d (the field's maintained geodesy library; no
ellipsoid maths by hand here) and then applied as a 3×3 matrix. The rotation differs
from the plain NED↔ENU axis swap by the angle between the two tangent planes, about
1.6e-7 rad per metre between the origins (1.5e-6 rad for origins 10 m apart).

Altitudes are metres above mean sea level, as MAVLink gives them (GPS_GLOBAL_ORIGIN,
HOME_POSITION, GLOBAL_POSITION_INT). pymap3d takes them as heights above the
ellipsoid: the geoid's separation from the ellipsoid changes by centimetres over the
kilometres of a flight area, so differences of altitude, which are all that the frames
depend on, stay right.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from groundstation.errors import GroundStationError

FloatArray = NDArray[np.float64]

MAX_ALTITUDE_AMSL_M = 100_000.0
"""Altitudes beyond ±this (m) are taken for a malformed value, not a place."""


class GeodesyError(GroundStationError, ValueError):
    """A geodetic value that cannot be a place on Earth (NaN, latitude beyond ±90°, ...)."""


@dataclass(frozen=True, slots=True)
class GeodeticPoint:
    """A place on the WGS-84 ellipsoid.

    Attributes:
        latitude_deg: Geodetic latitude, degrees in [−90, 90].
        longitude_deg: Longitude, degrees in [−180, 180].
        altitude_amsl_m: Altitude above mean sea level, m (finite, within ±100 km).

    Raises:
        GeodesyError: On a value out of range or not finite.
    """

    latitude_deg: float
    longitude_deg: float
    altitude_amsl_m: float

    def __post_init__(self) -> None:
        for name, low, high in (
            ("latitude_deg", -90.0, 90.0),
            ("longitude_deg", -180.0, 180.0),
            ("altitude_amsl_m", -MAX_ALTITUDE_AMSL_M, MAX_ALTITUDE_AMSL_M),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
                raise GeodesyError(f"{name} must be a number, got {value!r}")
            number = float(value)
            if not (math.isfinite(number) and low <= number <= high):
                raise GeodesyError(
                    f"{name} must be finite and in [{low:g}, {high:g}], got {value!r}"
                )
            object.__setattr__(self, name, number)

    @classmethod
    def from_mavlink(cls, latitude_e7: int, longitude_e7: int, altitude_mm: int) -> GeodeticPoint:
        """The point of MAVLink's integer fields (1e-7 degrees, millimetres AMSL).

        Raises:
            GeodesyError: If the fields are out of range.
        """
        return cls(latitude_e7 * 1e-7, longitude_e7 * 1e-7, altitude_mm * 1e-3)

    def to_mavlink(self) -> tuple[int, int, int]:
        """(latitude 1e-7 deg, longitude 1e-7 deg, altitude mm AMSL), rounded."""
        return (
            round(self.latitude_deg * 1e7),
            round(self.longitude_deg * 1e7),
            round(self.altitude_amsl_m * 1000.0),
        )

    def __str__(self) -> str:
        return (
            f"({self.latitude_deg:.7f}°, {self.longitude_deg:.7f}°, {self.altitude_amsl_m:.2f} m)"
        )


DEFAULT_WORLD_ORIGIN = GeodeticPoint(-35.363261, 149.165230, 584.0)
"""The world origin when a mission names none: ArduPilot SITL's default home (CMAC,
Canberra). Simulated and SITL vehicles are placed about it (their start_m)."""


def _vector3(values: ArrayLike, name: str) -> FloatArray:
    out = np.asarray(values, dtype=np.float64)
    if out.shape != (3,):
        raise GeodesyError(f"{name} must have 3 entries, got shape {out.shape}")
    if not np.all(np.isfinite(out)):
        raise GeodesyError(f"{name} must be finite, got {out.tolist()}")
    return out


def enu_to_geodetic(position_enu_m: ArrayLike, origin: GeodeticPoint) -> GeodeticPoint:
    """The place at ``position_enu_m`` (east, north, up; m) in the ENU frame about ``origin``.

    Raises:
        GeodesyError: A non-finite position or one that is not a place on Earth.
    """
    e, n, u = _vector3(position_enu_m, "position_enu_m")
    lat, lon, alt = pymap3d.enu2geodetic(
        e, n, u, origin.latitude_deg, origin.longitude_deg, origin.altitude_amsl_m
    )
    return GeodeticPoint(float(lat), _wrap_longitude(float(lon)), float(alt))


def geodetic_to_enu(point: GeodeticPoint, origin: GeodeticPoint) -> FloatArray:
    """(3,) position of ``point`` (east, north, up; m) in the ENU frame about ``origin``."""
    e, n, u = pymap3d.geodetic2enu(
        point.latitude_deg,
        point.longitude_deg,
        point.altitude_amsl_m,
        origin.latitude_deg,
        origin.longitude_deg,
        origin.altitude_amsl_m,
    )
    return np.array([float(e), float(n), float(u)])


def ned_to_geodetic(position_ned_m: ArrayLike, origin: GeodeticPoint) -> GeodeticPoint:
    """The place at ``position_ned_m`` (north, east, down; m) in the NED frame about ``origin``.

    Raises:
        GeodesyError: A non-finite position or one that is not a place on Earth.
    """
    n, e, d = _vector3(position_ned_m, "position_ned_m")
    lat, lon, alt = pymap3d.ned2geodetic(
        n, e, d, origin.latitude_deg, origin.longitude_deg, origin.altitude_amsl_m
    )
    return GeodeticPoint(float(lat), _wrap_longitude(float(lon)), float(alt))


def geodetic_to_ned(point: GeodeticPoint, origin: GeodeticPoint) -> FloatArray:
    """(3,) position of ``point`` (north, east, down; m) in the NED frame about ``origin``."""
    n, e, d = pymap3d.geodetic2ned(
        point.latitude_deg,
        point.longitude_deg,
        point.altitude_amsl_m,
        origin.latitude_deg,
        origin.longitude_deg,
        origin.altitude_amsl_m,
    )
    return np.array([float(n), float(e), float(d)])


def origin_placing(point: GeodeticPoint, position_enu_m: ArrayLike) -> GeodeticPoint:
    """The origin of the ENU frame in which ``point`` lies at ``position_enu_m``.

    This is how a mission anchored on a vehicle gets its world origin: the vehicle's
    EKF origin is to lie at its ``start_m``. One step back from ``point`` by the
    position, then three corrections for the tilt between the two tangent planes (each
    shrinks the error by a factor of about the distance over the Earth's radius, times
    tan(latitude)): the result puts ``point`` at ``position_enu_m`` to a micrometre for
    any flight area of a few kilometres.

    Raises:
        GeodesyError: A non-finite position or one that leads off the Earth.
    """
    target = _vector3(position_enu_m, "position_enu_m")
    origin = enu_to_geodetic(-target, point)
    for _ in range(3):
        error = geodetic_to_enu(point, origin) - target
        origin = enu_to_geodetic(error, origin)
    return origin


def _wrap_longitude(longitude_deg: float) -> float:
    if -180.0 <= longitude_deg <= 180.0:
        return longitude_deg
    return (longitude_deg + 180.0) % 360.0 - 180.0


def _ecef_to_local(origin: GeodeticPoint, convert: str) -> FloatArray:
    """3×3 matrix taking ECEF vectors to the local frame about ``origin`` (``"ned"`` or
    ``"enu"``), column j being pymap3d's image of ECEF axis j."""
    fn = pymap3d.ecef2nedv if convert == "ned" else pymap3d.ecef2enuv
    columns = [
        [float(c) for c in fn(*axis, origin.latitude_deg, origin.longitude_deg)]
        for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    ]
    return np.array(columns, dtype=np.float64).T


def _half_open(angle_rad: float) -> float:
    return -math.pi if angle_rad >= math.pi else angle_rad


def _vectors(values: ArrayLike, name: str) -> FloatArray:
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (3,) and (v.ndim != 2 or v.shape[1] != 3):
        raise GeodesyError(f"{name} must have shape (3,) or (n, 3), got {v.shape}")
    return v


@dataclass(frozen=True, slots=True)
class FrameTransform:
    """The rigid map between one vehicle's NED frame and the world ENU frame.

    The vehicle's frame is NED (north, east, down; m) about its EKF origin, as its
    LOCAL_POSITION_NED and SET_POSITION_TARGET_LOCAL_NED are; the world frame is ENU
    (east, north, up; m) about the world origin. Positions map with the rotation and
    the translation, velocities, accelerations and headings with the rotation only.
    Every method takes one vector (3,) or n vectors (n, 3) and returns a new array of
    the same shape (NaN stays NaN; callers check finiteness first).

    Attributes:
        ekf_origin: The vehicle's EKF origin.
        world_origin: The world origin.
        rotation_ned_to_enu: (3, 3) read-only: vehicle NED vector → world ENU vector.
        ekf_origin_enu_m: (3,) read-only: the EKF origin in world ENU, m.
    """

    ekf_origin: GeodeticPoint
    world_origin: GeodeticPoint
    rotation_ned_to_enu: FloatArray = field(init=False, repr=False)
    ekf_origin_enu_m: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # vehicle NED -> ECEF is the transpose of pymap3d's ECEF -> NED at the EKF origin.
        ned_from_ecef = _ecef_to_local(self.ekf_origin, "ned")
        enu_from_ecef = _ecef_to_local(self.world_origin, "enu")
        rotation = enu_from_ecef @ ned_from_ecef.T
        translation = geodetic_to_enu(self.ekf_origin, self.world_origin)
        rotation.setflags(write=False)
        translation.setflags(write=False)
        object.__setattr__(self, "rotation_ned_to_enu", rotation)
        object.__setattr__(self, "ekf_origin_enu_m", translation)

    def ned_to_world_enu(self, position_ned_m: ArrayLike) -> FloatArray:
        """World ENU position (m) of a position in the vehicle's NED frame (m)."""
        p = _vectors(position_ned_m, "position_ned_m")
        return p @ self.rotation_ned_to_enu.T + self.ekf_origin_enu_m

    def world_enu_to_ned(self, position_enu_m: ArrayLike) -> FloatArray:
        """Position in the vehicle's NED frame (m) of a world ENU position (m)."""
        q = _vectors(position_enu_m, "position_enu_m")
        return (q - self.ekf_origin_enu_m) @ self.rotation_ned_to_enu

    def rotate_ned_to_world_enu(self, vector_ned: ArrayLike) -> FloatArray:
        """A vehicle-NED vector (velocity m/s, acceleration m/s², ...) in world ENU."""
        v = _vectors(vector_ned, "vector_ned")
        return v @ self.rotation_ned_to_enu.T

    def rotate_world_enu_to_ned(self, vector_enu: ArrayLike) -> FloatArray:
        """A world-ENU vector (velocity m/s, acceleration m/s², ...) in the vehicle's NED."""
        v = _vectors(vector_enu, "vector_enu")
        return v @ self.rotation_ned_to_enu

    def yaw_ned_to_world_enu(self, yaw_ned_rad: float) -> float:
        """World yaw (from east, counter-clockwise; rad in [−π, π)) of a vehicle NED yaw
        (from north, clockwise; rad)."""
        heading = np.array([math.cos(yaw_ned_rad), math.sin(yaw_ned_rad), 0.0])
        x, y, _ = self.rotate_ned_to_world_enu(heading)
        return _half_open(math.atan2(float(y), float(x)))

    def yaw_world_enu_to_ned(self, yaw_enu_rad: float) -> float:
        """Vehicle NED yaw (from north, clockwise; rad in [−π, π)) of a world ENU yaw."""
        heading = np.array([math.cos(yaw_enu_rad), math.sin(yaw_enu_rad), 0.0])
        north, east, _ = self.rotate_world_enu_to_ned(heading)
        return _half_open(math.atan2(float(east), float(north)))


__all__ = [
    "DEFAULT_WORLD_ORIGIN",
    "FrameTransform",
    "GeodesyError",
    "GeodeticPoint",
    "enu_to_geodetic",
    "geodetic_to_enu",
    "geodetic_to_ned",
    "ned_to_geodetic",
    "origin_placing",
]
