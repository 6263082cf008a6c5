"""The geofence: a vertical prism over a simple polygon in the world frame (ENU).

The fence is the closed set {(x, y, z) : (x, y) in the polygon, z_min <= z <= z_max}.
Its signed distance is positive inside (the distance to the nearest wall, floor or
ceiling) and negative outside (minus the Euclidean distance to the prism), so that
``contains(p)`` is exactly ``distance_inside_m(p) >= 0``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bridges.base import FloatArray

Point = tuple[float, float]


def _orient(a: Point, b: Point, c: Point) -> float:
    """Twice the signed area of the triangle (a, b, c): > 0 when counter-clockwise."""
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _on_segment(a: Point, b: Point, p: Point) -> bool:
    """Whether p, known to be collinear with a and b, lies on the segment [a, b]."""
    return min(a[0], b[0]) <= p[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= p[1] <= max(a[1], b[1])


def _segments_meet(a: Point, b: Point, c: Point, d: Point) -> bool:
    """Whether the closed segments [a, b] and [c, d] have a point in common."""
    d1, d2 = _orient(c, d, a), _orient(c, d, b)
    d3, d4 = _orient(a, b, c), _orient(a, b, d)
    if ((d1 > 0 > d2) or (d1 < 0 < d2)) and ((d3 > 0 > d4) or (d3 < 0 < d4)):
        return True
    return (
        (d1 == 0 and _on_segment(c, d, a))
        or (d2 == 0 and _on_segment(c, d, b))
        or (d3 == 0 and _on_segment(a, b, c))
        or (d4 == 0 and _on_segment(a, b, d))
    )


def _fmt(p: Point) -> str:
    return f"({p[0]:.3g}, {p[1]:.3g})"


def _check_simple(vertices: list[Point]) -> None:
    """Raise ValueError unless ``vertices`` describe a simple polygon of positive area."""
    k = len(vertices)
    edges = [(vertices[i], vertices[(i + 1) % k]) for i in range(k)]
    for i, (a, b) in enumerate(edges):
        if a == b:
            if i == k - 1:
                raise ValueError(
                    f"geofence polygon: the last vertex repeats the first {_fmt(a)}; "
                    "list each vertex once (the polygon closes itself)"
                )
            raise ValueError(f"geofence polygon: vertices {i} and {i + 1} coincide at {_fmt(a)}")
    for i in range(k):
        a, b = edges[i]
        # Adjacent edges share vertex b; they must not double back along each other.
        c = edges[(i + 1) % k][1]
        if (
            _orient(a, b, c) == 0
            and (b[0] - a[0]) * (c[0] - b[0]) + (b[1] - a[1]) * (c[1] - b[1]) < 0
        ):
            raise ValueError(
                f"geofence polygon: edges {i} and {(i + 1) % k} fold back on each other "
                f"at vertex {(i + 1) % k} {_fmt(b)}"
            )
        for j in range(i + 2, k):
            if i == 0 and j == k - 1:
                continue  # adjacent through vertex 0
            c, d = edges[j]
            if _segments_meet(a, b, c, d):
                raise ValueError(
                    f"geofence polygon is self-intersecting: edge {i} {_fmt(a)}-{_fmt(b)} "
                    f"meets edge {j} {_fmt(c)}-{_fmt(d)}"
                )
    xs = np.array([p[0] for p in vertices])
    ys = np.array([p[1] for p in vertices])
    area = 0.5 * abs(float(np.dot(xs, np.roll(ys, -1)) - np.dot(ys, np.roll(xs, -1))))
    extent = max(float(np.ptp(xs)), float(np.ptp(ys)))
    if area <= 1e-12 * extent * extent:
        raise ValueError(f"geofence polygon is degenerate: area {area:.3g} m²")


ON_BOUNDARY_M = 1e-12
"""A point this close to a wall is on it (the boundary is inside): a picometre, far
below any position a vehicle reports and above the rounding of the distance to a wall
of a fence within kilometres of the world origin."""


@dataclass(frozen=True, slots=True, eq=False)
class Geofence:
    """Where the flock may be: a simple polygon in the xy plane between two altitudes.

    Equality is identity (the polygon is an array); compare ``polygon_enu_m`` with numpy.

    Attributes:
        polygon_enu_m: (k, 2) vertices in the world xy plane (ENU), k >= 3, in either
            orientation, each listed once. Stored as a read-only copy.
        altitude_min_m: Floor (z, ENU up), m.
        altitude_max_m: Ceiling, m.

    Raises:
        ValueError: If the polygon has the wrong shape, is not finite, has repeated
            vertices, zero area or crossing edges, or if not altitude_min < altitude_max.
    """

    polygon_enu_m: FloatArray
    altitude_min_m: float
    altitude_max_m: float

    def __post_init__(self) -> None:
        polygon = np.array(self.polygon_enu_m, dtype=np.float64, copy=True)
        if polygon.ndim != 2 or polygon.shape[1] != 2 or polygon.shape[0] < 3:
            raise ValueError(
                f"geofence polygon must be (k, 2) with k >= 3 vertices, got shape {polygon.shape}"
            )
        if not np.all(np.isfinite(polygon)):
            raise ValueError("geofence polygon has non-finite vertices")
        low, high = float(self.altitude_min_m), float(self.altitude_max_m)
        if not (math.isfinite(low) and math.isfinite(high)):
            raise ValueError(f"geofence altitudes must be finite, got [{low}, {high}] m")
        if not low < high:
            raise ValueError(
                f"geofence altitude_min_m ({low} m) must be below altitude_max_m ({high} m)"
            )
        _check_simple([(float(x), float(y)) for x, y in polygon])
        polygon.setflags(write=False)
        object.__setattr__(self, "polygon_enu_m", polygon)
        object.__setattr__(self, "altitude_min_m", low)
        object.__setattr__(self, "altitude_max_m", high)

    @classmethod
    def box(
        cls,
        min_enu_m: Sequence[float] | FloatArray,
        max_enu_m: Sequence[float] | FloatArray,
        altitude_min_m: float,
        altitude_max_m: float,
    ) -> Geofence:
        """An axis-aligned box.

        Args:
            min_enu_m: (2,) lower xy corner (x east, y north), m.
            max_enu_m: (2,) upper xy corner, m.
            altitude_min_m: Floor, m.
            altitude_max_m: Ceiling, m.
        """
        lo = np.asarray(min_enu_m, dtype=np.float64).reshape(-1)
        hi = np.asarray(max_enu_m, dtype=np.float64).reshape(-1)
        if lo.shape != (2,) or hi.shape != (2,):
            raise ValueError(
                f"geofence box corners must be (2,) xy points, got {lo.shape} and {hi.shape}"
            )
        if not (lo[0] < hi[0] and lo[1] < hi[1]):
            raise ValueError(f"geofence box: min corner {lo} must be below max corner {hi}")
        polygon = [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]
        return cls(np.array(polygon), altitude_min_m, altitude_max_m)

    def horizontal_distance_inside_m(self, position_enu_m: Sequence[float] | FloatArray) -> float:
        """Signed distance of the xy point to the polygon's boundary (+ inside, − outside).

        Args:
            position_enu_m: (2,) or (3,) world position; only x and y are used.

        Returns:
            Metres; ``-inf`` for a non-finite point (unknown is not inside).
        """
        p = np.asarray(position_enu_m, dtype=np.float64).reshape(-1)
        if p.shape not in ((2,), (3,)):
            raise ValueError(f"position must have 2 or 3 entries, got {p.shape}")
        if not np.all(np.isfinite(p[:2])):
            return -math.inf
        x, y = float(p[0]), float(p[1])
        a = self.polygon_enu_m
        b = np.roll(a, -1, axis=0)
        ab = b - a
        ap = np.array([x, y]) - a
        t = np.clip(np.einsum("ij,ij->i", ap, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
        distance = float(np.min(np.linalg.norm(ap - t[:, None] * ab, axis=1)))
        # Crossing number with a half-open rule on y, so a vertex is counted once.
        ay, by = a[:, 1], b[:, 1]
        straddles = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[:, 0] + (y - ay) * ab[:, 0] / (by - ay)
        inside = bool(np.count_nonzero(straddles & (x_cross > x)) % 2)
        if distance <= ON_BOUNDARY_M:
            # On a wall to rounding (the projection onto it is off by a few ulps): the
            # boundary belongs to the fence, whichever side the crossing count saw.
            return 0.0
        return distance if inside else -distance

    def distance_inside_m(self, position_enu_m: Sequence[float] | FloatArray) -> float:
        """Signed distance to the fence: + inside (to the nearest wall, floor or ceiling).

        Args:
            position_enu_m: (3,) world position (ENU), m.

        Returns:
            Metres, positive inside, negative outside (minus the distance to the prism),
            ``-inf`` for a non-finite position.
        """
        p = np.asarray(position_enu_m, dtype=np.float64).reshape(-1)
        if p.shape != (3,):
            raise ValueError(f"position must have 3 entries, got {p.shape}")
        if not np.all(np.isfinite(p)):
            return -math.inf
        horizontal = self.horizontal_distance_inside_m(p)
        z = float(p[2])
        vertical = min(z - self.altitude_min_m, self.altitude_max_m - z)
        if horizontal >= 0.0 and vertical >= 0.0:
            return min(horizontal, vertical)
        return -math.hypot(max(-horizontal, 0.0), max(-vertical, 0.0))

    def contains(self, position_enu_m: Sequence[float] | FloatArray) -> bool:
        """Whether the (3,) world position is inside the fence (boundary included)."""
        return self.distance_inside_m(position_enu_m) >= 0.0


__all__ = ["Geofence"]
