"""Inner approximations of the balls and of the separation constraints really lie inside."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from groundstation.control.geometry import inscribed_polytope, separating_normal
from groundstation.errors import ModelError

_SIDES_2D = st.integers(min_value=4, max_value=32)
# 3-D vertex enumeration is over all 3-subsets of 2 + 3·sides normals: keep it small.
_SIDES_3D = st.integers(min_value=4, max_value=10)
_FINITE = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)


def _directions(dim: int) -> st.SearchStrategy[np.ndarray]:
    return arrays(np.float64, (dim,), elements=st.floats(-1.0, 1.0)).filter(
        lambda v: float(np.linalg.norm(v)) > 1e-3
    )


def _polytope_cases() -> st.SearchStrategy[tuple[int, int]]:
    return st.one_of(
        st.tuples(st.just(2), _SIDES_2D),
        st.tuples(st.just(3), _SIDES_3D),
    )


@settings(max_examples=40, deadline=None)
@given(case=_polytope_cases())
def test_vertices_lie_in_the_unit_ball_and_touch_it(case: tuple[int, int]) -> None:
    dim, sides = case
    poly = inscribed_polytope(dim, sides)
    norms = np.linalg.norm(poly.vertices, axis=1)
    assert poly.vertices.shape[1] == dim
    assert np.all(norms <= 1.0 + 1e-12)
    assert np.max(norms) == pytest.approx(1.0, abs=1e-12)
    # Every vertex is a point of the polytope with at least `dim` active sides.
    slack = poly.normals @ poly.vertices.T - poly.offset
    assert np.all(slack <= 1e-9)
    assert np.all(np.sum(np.abs(slack) <= 1e-9, axis=0) >= dim)
    np.testing.assert_allclose(np.linalg.norm(poly.normals, axis=1), 1.0, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(case=_polytope_cases(), data=st.data())
def test_polytope_boundary_lies_inside_the_unit_ball(
    case: tuple[int, int], data: st.DataObject
) -> None:
    # Along any direction d the polytope ends at t* = offset / max_k(n_k·d): the radial
    # function. The polytope is inside the ball iff t*·||d|| <= 1 for every d; this checks
    # the polytope itself, not the enumerated vertices.
    dim, sides = case
    poly = inscribed_polytope(dim, sides)
    d = data.draw(_directions(dim))
    reach = float(np.max(poly.normals @ d))
    assert reach > 0.0  # bounded in every direction
    boundary = poly.offset / reach * d
    assert np.linalg.norm(boundary) <= 1.0 + 1e-12
    # ... and it contains the ball of radius `offset` (normals are unit vectors).
    assert np.linalg.norm(boundary) >= poly.offset - 1e-12


@pytest.mark.parametrize(("dim", "sides"), [(2, 4), (2, 8), (2, 13), (3, 4), (3, 8)])
def test_random_points_of_the_polytope_are_in_the_ball(dim: int, sides: int) -> None:
    poly = inscribed_polytope(dim, sides)
    rng = np.random.default_rng(sides)
    points = rng.uniform(-1.5, 1.5, size=(20000, dim))
    inside = np.all(points @ poly.normals.T <= poly.offset, axis=1)
    assert inside.sum() > 1000  # the sample really exercises the polytope
    assert np.all(np.linalg.norm(points[inside], axis=1) <= 1.0 + 1e-12)
    # Convex combinations of the vertices are in the polytope.
    weights = rng.dirichlet(np.ones(len(poly.vertices)), size=500)
    combos = weights @ poly.vertices
    assert np.all(combos @ poly.normals.T <= poly.offset + 1e-12)


@settings(max_examples=30, deadline=None)
@given(sides=_SIDES_2D)
def test_2d_offset_is_cos_pi_over_sides(sides: int) -> None:
    poly = inscribed_polytope(2, sides)
    assert poly.offset == pytest.approx(math.cos(math.pi / sides), abs=1e-12)
    assert poly.normals.shape == (sides, 2)
    assert len(poly.vertices) == sides
    np.testing.assert_allclose(np.linalg.norm(poly.vertices, axis=1), 1.0, atol=1e-12)


def test_3d_polytope_is_a_reasonable_approximation() -> None:
    poly = inscribed_polytope(3, 8)
    assert poly.normals.shape == (2 + 3 * 8, 3)
    # Inner ball radius: a polytope shrunk to nothing would also be "inside".
    assert poly.offset > 0.85


@pytest.mark.parametrize(("dim", "sides"), [(1, 8), (4, 8), (2, 3), (3, 2)])
def test_no_polytope_for_bad_arguments(dim: int, sides: int) -> None:
    with pytest.raises(ModelError):
        inscribed_polytope(dim, sides)


@settings(max_examples=100, deadline=None)
@given(
    point=arrays(np.float64, (3,), elements=_FINITE),
    other=arrays(np.float64, (3,), elements=_FINITE),
)
def test_separating_normal_is_a_unit_vector(point: np.ndarray, other: np.ndarray) -> None:
    fallback = np.array([0.0, 1.0, 0.0])
    n = separating_normal(point, other, fallback)
    assert n.shape == (3,)
    if np.linalg.norm(point - other) > 1e-9:
        assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-12)
        # It points from `other` to `point`: the half-space holds `point` itself.
        assert n @ (point - other) == pytest.approx(np.linalg.norm(point - other), rel=1e-9)
    else:
        np.testing.assert_array_equal(n, fallback)


def test_separating_normal_of_coincident_points_is_the_fallback() -> None:
    fallback = np.array([0.6, 0.8])
    np.testing.assert_array_equal(
        separating_normal(np.ones(2), np.ones(2), fallback), np.array([0.6, 0.8])
    )


def test_separating_normal_broadcasts_over_rows() -> None:
    points = np.array([[3.0, 4.0], [1.0, 1.0], [0.0, -2.0]])
    others = np.array([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    n = separating_normal(points, others, np.array([1.0, 0.0]))
    np.testing.assert_allclose(n, [[0.6, 0.8], [1.0, 0.0], [0.0, -1.0]], atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(
    plan=arrays(np.float64, (2,), elements=_FINITE),
    plan_other=arrays(np.float64, (2,), elements=_FINITE),
    q=arrays(np.float64, (2,), elements=_FINITE),
    o=arrays(np.float64, (2,), elements=_FINITE),
    r=st.floats(min_value=0.0, max_value=100.0),
)
def test_half_space_implies_the_distance(
    plan: np.ndarray, plan_other: np.ndarray, q: np.ndarray, o: np.ndarray, r: float
) -> None:
    # The linearised constraints (6), (16): n·(q - o) >= r with n from the *plans*, not
    # from q and o themselves; Cauchy-Schwarz makes it an inner approximation.
    n = separating_normal(plan, plan_other, np.array([1.0, 0.0]))
    if n @ (q - o) >= r:
        # math.hypot, not np.linalg.norm: the latter squares first and underflows to 0
        # for distances below ~1e-154 (hypothesis found one).
        assert math.hypot(*(q - o)) >= r * (1.0 - 1e-12)


def test_half_space_is_tight_along_its_normal() -> None:
    # Not a vacuous implication: points of the half-space's boundary on the normal's line
    # are exactly at distance r, and off it strictly farther.
    rng = np.random.default_rng(0)
    for _ in range(50):
        o = rng.normal(size=2)
        n = separating_normal(rng.normal(size=2), np.zeros(2), np.array([1.0, 0.0]))
        r = rng.uniform(0.5, 5.0)
        tangent = np.array([-n[1], n[0]])
        s = rng.normal()
        q = o + r * n + s * tangent
        assert n @ (q - o) == pytest.approx(r)
        assert np.linalg.norm(q - o) == pytest.approx(math.hypot(r, s))
