"""The geofence: containment and signed distance for boxes, convex and concave polygons."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from groundstation.safety.fence import Geofence

_COORD = st.floats(-20.0, 20.0, allow_nan=False)
_POINT = st.tuples(_COORD, _COORD, _COORD)

BOX_LO, BOX_HI = np.array([-3.0, -1.0]), np.array([5.0, 4.0])
BOX = Geofence.box(BOX_LO, BOX_HI, 0.5, 4.0)

# L shape = the union of two boxes A = [0,4]x[0,2] and B = [0,2]x[0,4]; its notch is the
# concave corner at (2, 2).
L_VERTICES = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 2.0], [2.0, 2.0], [2.0, 4.0], [0.0, 4.0]])
L_ALT = (0.0, 3.0)
L_SHAPE = Geofence(L_VERTICES, *L_ALT)
L_PARTS = (
    (np.array([0.0, 0.0]), np.array([4.0, 2.0])),
    (np.array([0.0, 0.0]), np.array([2.0, 4.0])),
)

HEXAGON_R = 3.0
_ANGLES = np.linspace(0.0, 2.0 * np.pi, 6, endpoint=False) + 0.3
HEXAGON = Geofence(HEXAGON_R * np.stack([np.cos(_ANGLES), np.sin(_ANGLES)], axis=1), -1.0, 2.0)

FENCES = {"box": BOX, "L": L_SHAPE, "hexagon": HEXAGON}


def _box_signed_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Analytic signed distance of a point to an axis-aligned 3-D box."""
    if np.all(p >= lo) and np.all(p <= hi):
        return float(np.min(np.concatenate([p - lo, hi - p])))
    return -float(np.linalg.norm(p - np.clip(p, lo, hi)))


def _box3(lo2: np.ndarray, hi2: np.ndarray, alt: tuple[float, float]) -> tuple[np.ndarray, ...]:
    return np.array([lo2[0], lo2[1], alt[0]]), np.array([hi2[0], hi2[1], alt[1]])


@settings(max_examples=200, deadline=None)
@given(u=st.tuples(*(st.floats(0.0, 1.0),) * 3))
@example(u=(1.0, 0.7711754509823461, 0.0))  # on a wall; its projection is off by ulps
def test_a_point_inside_a_box_is_contained(u: tuple[float, float, float]) -> None:
    lo, hi = _box3(BOX_LO, BOX_HI, (0.5, 4.0))
    p = lo + np.array(u) * (hi - lo)
    assert BOX.contains(p)
    assert BOX.distance_inside_m(p) == pytest.approx(_box_signed_distance(p, lo, hi), abs=1e-12)


@settings(max_examples=300, deadline=None)
@given(p=_POINT)
def test_box_distance_is_the_analytic_signed_distance(p: tuple[float, float, float]) -> None:
    lo, hi = _box3(BOX_LO, BOX_HI, (0.5, 4.0))
    expected = _box_signed_distance(np.array(p), lo, hi)
    assert BOX.distance_inside_m(p) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("name", sorted(FENCES))
@settings(max_examples=200, deadline=None)
@given(p=_POINT)
def test_distance_sign_agrees_with_contains(name: str, p: tuple[float, float, float]) -> None:
    fence = FENCES[name]
    d = fence.distance_inside_m(p)
    assert math.isfinite(d)
    assert fence.contains(p) == (d >= 0.0)


@pytest.mark.parametrize("name", sorted(FENCES))
@settings(max_examples=200, deadline=None)
@given(p=_POINT, q=_POINT)
def test_signed_distance_is_one_lipschitz(
    name: str, p: tuple[float, float, float], q: tuple[float, float, float]
) -> None:
    fence = FENCES[name]
    gap = float(np.linalg.norm(np.subtract(p, q)))
    assert abs(fence.distance_inside_m(p) - fence.distance_inside_m(q)) <= gap + 1e-9


@settings(max_examples=300, deadline=None)
@given(p=_POINT)
def test_concave_polygon_is_the_union_of_its_boxes(p: tuple[float, float, float]) -> None:
    point = np.array(p)
    parts = [_box_signed_distance(point, *_box3(lo, hi, L_ALT)) for lo, hi in L_PARTS]
    # Away from the boundary, containment is decidable from the parts.
    assume(all(abs(d) > 1e-9 for d in parts))
    inside_parts = max(parts) > 0.0
    assert L_SHAPE.contains(point) == inside_parts
    d = L_SHAPE.distance_inside_m(point)
    if inside_parts:
        # A ball that fits in one part fits in the union.
        assert d >= max(parts) - 1e-12
    else:
        # The distance to a union is the smallest distance to its parts.
        assert d == pytest.approx(max(parts), abs=1e-12)


@pytest.mark.parametrize(
    ("point", "contained", "distance"),
    [
        ((1.0, 1.0, 1.0), True, 1.0),
        ((3.0, 1.0, 1.5), True, 1.0),
        ((1.0, 3.0, 1.5), True, 1.0),
        ((3.0, 3.0, 1.5), False, -1.0),  # in the notch, 1 m from both walls
        ((2.5, 2.2, 1.5), False, -0.2),  # in the notch, just above edge (2,2)-(4,2)
        ((5.0, 3.0, 1.5), False, -math.sqrt(2.0)),  # beyond the notch, nearest vertex (4, 2)
        ((2.0, 3.0, 1.5), True, 0.0),  # on the concave wall
        ((4.0, 2.0, 1.5), True, 0.0),  # on a vertex
        ((1.0, 1.0, 3.5), False, -0.5),  # above the ceiling
        ((-1.0, 1.0, -1.0), False, -math.sqrt(2.0)),  # outside and below
        ((1.5, 1.5, 0.2), True, 0.2),  # the floor is nearer than any wall
    ],
)
def test_concave_polygon_known_points(
    point: tuple[float, float, float], contained: bool, distance: float
) -> None:
    assert L_SHAPE.contains(point) == contained
    assert L_SHAPE.distance_inside_m(point) == pytest.approx(distance, abs=1e-12)


@settings(max_examples=300, deadline=None)
@given(x=_COORD, y=_COORD)
def test_convex_polygon_inside_is_every_half_plane(x: float, y: float) -> None:
    vertices = HEXAGON.polygon_enu_m
    edges = np.roll(vertices, -1, axis=0) - vertices
    outward = np.stack([edges[:, 1], -edges[:, 0]], axis=1)  # counter-clockwise polygon
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    # Signed distance to each edge's line, positive on the inner side.
    to_lines = np.einsum("ij,ij->i", vertices - np.array([x, y]), outward)
    assume(np.all(np.abs(to_lines) > 1e-9))
    horizontal = HEXAGON.horizontal_distance_inside_m((x, y))
    if np.all(to_lines > 0.0):
        assert horizontal == pytest.approx(float(np.min(to_lines)), abs=1e-9)
    else:
        assert horizontal < 0.0
        assert -horizontal >= float(-np.min(to_lines)) - 1e-9


@settings(max_examples=100, deadline=None)
@given(p=_POINT)
def test_vertex_order_does_not_matter(p: tuple[float, float, float]) -> None:
    reversed_l = Geofence(L_VERTICES[::-1], *L_ALT)
    rotated_l = Geofence(np.roll(L_VERTICES, 2, axis=0), *L_ALT)
    d = L_SHAPE.distance_inside_m(p)
    assert reversed_l.distance_inside_m(p) == pytest.approx(d, abs=1e-12)
    assert rotated_l.distance_inside_m(p) == pytest.approx(d, abs=1e-12)


def test_non_finite_position_is_not_inside() -> None:
    assert BOX.distance_inside_m((math.nan, 0.0, 1.0)) == -math.inf
    assert not BOX.contains((0.0, 0.0, math.inf))
    assert BOX.horizontal_distance_inside_m((math.nan, 0.0)) == -math.inf


def test_wrong_position_shape_raises() -> None:
    with pytest.raises(ValueError, match="3 entries"):
        BOX.contains((0.0, 0.0))
    with pytest.raises(ValueError, match="2 or 3 entries"):
        BOX.horizontal_distance_inside_m((0.0,))


def test_polygon_is_stored_read_only() -> None:
    source = L_VERTICES.copy()
    fence = Geofence(source, *L_ALT)
    source[0, 0] = 100.0
    assert fence.polygon_enu_m[0, 0] == 0.0
    with pytest.raises(ValueError):
        fence.polygon_enu_m[0, 0] = 1.0


def test_box_builds_four_vertices() -> None:
    assert BOX.polygon_enu_m.shape == (4, 2)
    assert (BOX.altitude_min_m, BOX.altitude_max_m) == (0.5, 4.0)


@pytest.mark.parametrize(
    ("polygon", "match"),
    [
        ([[0, 0], [1, 0]], "k >= 3"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], r"\(k, 2\)"),
        ([[0, 0], [1, math.nan], [0, 1]], "non-finite"),
        ([[0, 0], [1, 0], [1, 0], [0, 1]], "vertices 1 and 2 coincide"),
        ([[0, 0], [1, 0], [1, 1], [0, 0]], "last vertex repeats the first"),
        ([[0, 0], [2, 2], [2, 0], [0, 2]], "self-intersecting"),  # bow tie
        ([[0, 0], [4, 0], [4, 4], [2, 0], [0, 4]], "self-intersecting"),  # vertex on an edge
        ([[0, 0], [1, 0], [2, 0]], "fold back"),  # collinear triangle
        ([[0, 0], [2, 0], [2, 2], [2, 1], [0, 2]], "fold back"),  # a spike
        ([[0, 0], [1, 0], [1e-9, 1e-20]], "degenerate"),
    ],
)
def test_bad_polygons_are_rejected_with_a_reason(polygon: list[list[float]], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Geofence(np.array(polygon, dtype=float), 0.0, 1.0)


@pytest.mark.parametrize(
    ("low", "high"), [(1.0, 1.0), (2.0, 1.0), (math.nan, 1.0), (0.0, math.inf)]
)
def test_bad_altitudes_are_rejected(low: float, high: float) -> None:
    with pytest.raises(ValueError, match="altitude"):
        Geofence.box((0.0, 0.0), (1.0, 1.0), low, high)


@pytest.mark.parametrize(
    ("lo", "hi", "match"),
    [((0.0, 0.0), (0.0, 1.0), "below max corner"), ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), r"\(2,\)")],
)
def test_bad_boxes_are_rejected(lo: tuple[float, ...], hi: tuple[float, ...], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Geofence.box(lo, hi, 0.0, 1.0)
