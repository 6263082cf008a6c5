"""The choke point: whatever goes in, what comes out is finite and within the limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridges.base import Setpoint, SetpointKind
from groundstation.safety.choke import VehicleLimits, choke, within_limits

LIMITS = VehicleLimits(
    max_speed_mps=2.0,
    max_accel_mps2=3.0,
    max_climb_mps=1.0,
    max_descent_mps=0.7,
    max_vertical_accel_mps2=1.5,
)

# Anything a buggy controller could produce: NaN, ±inf, huge, tiny, subnormal.
_ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
_FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64)
_KINDS = st.sampled_from(list(SetpointKind))
_LIMITS = st.builds(
    VehicleLimits,
    max_speed_mps=st.floats(1e-6, 1e6),
    max_accel_mps2=st.floats(1e-6, 1e6),
    max_climb_mps=st.floats(1e-6, 1e6),
    max_descent_mps=st.floats(1e-6, 1e6),
    max_vertical_accel_mps2=st.floats(1e-6, 1e6),
)


def _setpoints(elements: st.SearchStrategy[float]) -> st.SearchStrategy[Setpoint]:
    vec = st.lists(elements, min_size=3, max_size=3)
    return st.builds(
        Setpoint,
        kind=_KINDS,
        velocity_enu_mps=vec,
        accel_enu_mps2=vec,
        yaw_enu_rad=st.none() | elements,
    )


def _assert_within(setpoint: Setpoint, limits: VehicleLimits) -> None:
    """The invariant, checked independently of ``within_limits``."""
    v, a = setpoint.velocity_enu_mps, setpoint.accel_enu_mps2
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(a))
    assert float(np.hypot(v[0], v[1])) <= limits.max_speed_mps
    assert -limits.max_descent_mps <= v[2] <= limits.max_climb_mps
    assert float(np.hypot(a[0], a[1])) <= limits.max_accel_mps2
    assert -limits.max_vertical_accel_mps2 <= a[2] <= limits.max_vertical_accel_mps2
    if setpoint.yaw_enu_rad is not None:
        assert math.isfinite(setpoint.yaw_enu_rad)
        assert abs(setpoint.yaw_enu_rad) <= math.pi


@settings(max_examples=400, deadline=None)
@given(setpoint=_setpoints(_ANY_FLOAT), limits=_LIMITS)
def test_output_is_always_finite_and_within_every_limit(
    setpoint: Setpoint, limits: VehicleLimits
) -> None:
    result = choke(setpoint, limits)
    _assert_within(result.setpoint, limits)
    assert within_limits(result.setpoint, limits)
    assert not (result.clamped and result.replaced)
    assert result.replaced == (not setpoint.is_finite())
    # Unchanged exactly when nothing was reported.
    untouched = not (result.clamped or result.replaced)
    assert (result.setpoint is setpoint) == untouched
    assert (result.reason == "") == untouched


@settings(max_examples=200, deadline=None)
@given(
    setpoint=_setpoints(st.floats(-1.0, 1.0)),
    limits=_LIMITS,
)
def test_an_in_limit_input_passes_unchanged(setpoint: Setpoint, limits: VehicleLimits) -> None:
    # Map the unit-box draws into the limits (0.99 of each bound, norms via /√2).
    k = 0.99 / math.sqrt(2.0)
    v = setpoint.velocity_enu_mps
    a = setpoint.accel_enu_mps2
    inside = Setpoint(
        setpoint.kind,
        [
            v[0] * k * limits.max_speed_mps,
            v[1] * k * limits.max_speed_mps,
            v[2] * 0.99 * (limits.max_climb_mps if v[2] > 0 else limits.max_descent_mps),
        ],
        [
            a[0] * k * limits.max_accel_mps2,
            a[1] * k * limits.max_accel_mps2,
            a[2] * 0.99 * limits.max_vertical_accel_mps2,
        ],
        None if setpoint.yaw_enu_rad is None else setpoint.yaw_enu_rad * math.pi,
    )
    result = choke(inside, limits)
    assert result.setpoint is inside
    assert (result.clamped, result.replaced, result.reason) == (False, False, "")


@settings(max_examples=200, deadline=None)
@given(
    x=_FINITE,
    y=_FINITE,
    limits=_LIMITS,
)
def test_horizontal_clamp_keeps_direction_and_reaches_the_bound(
    x: float, y: float, limits: VehicleLimits
) -> None:
    setpoint = Setpoint(SetpointKind.VELOCITY_ACCEL, [x, y, 0.0], [x, y, 0.0])
    result = choke(setpoint, limits)
    norm_in = math.hypot(x, y)
    for given_xy, bound in (
        (result.setpoint.velocity_enu_mps[:2], limits.max_speed_mps),
        (result.setpoint.accel_enu_mps2[:2], limits.max_accel_mps2),
    ):
        if norm_in <= bound:
            np.testing.assert_array_equal(given_xy, [x, y])
            continue
        assert result.clamped
        assert math.hypot(*given_xy) == pytest.approx(bound, rel=1e-9)
        # Same direction: the unit vectors agree.
        m = max(abs(x), abs(y))
        unit_in = np.array([x / m, y / m]) / math.hypot(x / m, y / m)
        np.testing.assert_allclose(given_xy / bound, unit_in, atol=1e-9)
    assert result.setpoint.kind is SetpointKind.VELOCITY_ACCEL


def test_vertical_is_clamped_separately_from_horizontal() -> None:
    result = choke(Setpoint(SetpointKind.VELOCITY, [1.0, 1.0, 5.0], [0.0, 0.0, -9.0]), LIMITS)
    assert result.clamped and not result.replaced
    np.testing.assert_array_equal(result.setpoint.velocity_enu_mps, [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(result.setpoint.accel_enu_mps2, [0.0, 0.0, -1.5])
    assert "climb 5 m/s > 1 m/s" in result.reason
    assert "downward accel 9 m/s² > 1.5 m/s²" in result.reason

    down = choke(Setpoint(SetpointKind.VELOCITY, [0.0, 0.0, -3.0], [0.0, 0.0, 0.0]), LIMITS)
    assert down.setpoint.velocity_enu_mps[2] == -0.7
    assert "descent 3 m/s > 0.7 m/s" in down.reason


def test_reason_gives_the_numbers() -> None:
    result = choke(Setpoint(SetpointKind.VELOCITY, [3.0, 4.0, 0.0], [0.0, 0.0, 0.0]), LIMITS)
    assert result.reason == "horizontal speed 5 m/s > 2 m/s"
    np.testing.assert_allclose(result.setpoint.velocity_enu_mps, [1.2, 1.6, 0.0])


@pytest.mark.parametrize(
    ("velocity", "accel", "yaw", "field"),
    [
        ([math.nan, 0.0, 0.0], [0.0, 0.0, 0.0], None, "velocity_enu_mps"),
        ([0.0, 0.0, math.inf], [0.0, 0.0, 0.0], None, "velocity_enu_mps"),
        ([0.0, 0.0, 0.0], [-math.inf, 0.0, 0.0], None, "accel_enu_mps2"),
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], math.nan, "yaw_enu_rad"),
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], math.inf, "yaw_enu_rad"),
    ],
)
def test_non_finite_anything_is_replaced_by_hover(
    velocity: list[float], accel: list[float], yaw: float | None, field: str
) -> None:
    result = choke(Setpoint(SetpointKind.VELOCITY_ACCEL, velocity, accel, yaw), LIMITS)
    assert result.replaced and not result.clamped
    hover = Setpoint.hover()
    assert result.setpoint.kind is hover.kind
    np.testing.assert_array_equal(result.setpoint.velocity_enu_mps, hover.velocity_enu_mps)
    np.testing.assert_array_equal(result.setpoint.accel_enu_mps2, hover.accel_enu_mps2)
    assert result.setpoint.yaw_enu_rad is None
    assert field in result.reason


@pytest.mark.parametrize(
    ("yaw", "expected"),
    [
        (math.pi, math.pi),
        (-math.pi, -math.pi),
        (0.5, 0.5),
        (3.0 * math.pi / 2.0, -math.pi / 2.0),
        (-5.0 * math.pi / 2.0, -math.pi / 2.0),
    ],
)
def test_yaw_is_wrapped_into_minus_pi_pi(yaw: float, expected: float) -> None:
    result = choke(Setpoint(SetpointKind.VELOCITY, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], yaw), LIMITS)
    assert result.setpoint.yaw_enu_rad == pytest.approx(expected, abs=1e-12)
    assert result.clamped == (abs(yaw) > math.pi)


def test_huge_components_do_not_overflow_into_inf() -> None:
    result = choke(
        Setpoint(SetpointKind.ACCEL, [1.7e308, -1.7e308, 1e308], [1.7e308, 1.7e308, 0.0]), LIMITS
    )
    assert result.clamped
    _assert_within(result.setpoint, LIMITS)
    np.testing.assert_allclose(
        result.setpoint.velocity_enu_mps[:2], [math.sqrt(2.0), -math.sqrt(2.0)], rtol=1e-9
    )


def test_within_limits_rejects_what_choke_would_change() -> None:
    assert within_limits(Setpoint.hover(), LIMITS)
    assert not within_limits(Setpoint(SetpointKind.VELOCITY, [2.1, 0, 0], [0, 0, 0]), LIMITS)
    assert not within_limits(Setpoint(SetpointKind.VELOCITY, [0, 0, 0], [0, 0, 0], 4.0), LIMITS)
    assert not within_limits(Setpoint(SetpointKind.VELOCITY, [math.nan, 0, 0], [0, 0, 0]), LIMITS)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, -math.inf, True, "2"])
@pytest.mark.parametrize(
    "name",
    [
        "max_speed_mps",
        "max_accel_mps2",
        "max_climb_mps",
        "max_descent_mps",
        "max_vertical_accel_mps2",
    ],
)
def test_limits_must_be_finite_and_positive(name: str, bad: object) -> None:
    kwargs: dict[str, object] = {"max_speed_mps": 1.0, "max_accel_mps2": 1.0, name: bad}
    with pytest.raises(ValueError, match=name):
        VehicleLimits(**kwargs)  # type: ignore[arg-type]


def test_excess_says_how_far_beyond_its_bound_the_worst_component_was() -> None:
    limits = VehicleLimits(max_speed_mps=2.0, max_accel_mps2=1.0)
    sp = Setpoint(SetpointKind.VELOCITY_ACCEL, np.array([3.0, 0.0, 0.0]), np.array([0.0, 1.1, 0.0]))
    res = choke(sp, limits)
    assert res.clamped and res.excess == pytest.approx(0.5)
    tiny = Setpoint(SetpointKind.VELOCITY_ACCEL, np.zeros(3), np.array([1.0 + 1e-12, 0.0, 0.0]))
    res = choke(tiny, limits)
    assert res.clamped and 0.0 < res.excess < 1e-9
    assert choke(Setpoint.hover(), limits).excess == 0.0
