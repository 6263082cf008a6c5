"""The time-scaled stop: bounded, on time, and in formation for vehicles that brake together."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.safety.stop import StopProfile

V_BAR, U_BAR = 0.9, 1.0


def _path(stop: StopProfile, t: np.ndarray) -> np.ndarray:
    return np.array([stop.at(float(x))[0] for x in t])


def test_the_stop_decelerates_within_the_bound_and_ends_at_rest_after_v_bar_over_u_bar() -> None:
    stop = StopProfile.begin(10.0, [1.0, 2.0], [0.6, -0.5], V_BAR, U_BAR)
    assert stop.duration_s == pytest.approx(V_BAR / U_BAR)
    p, v, a = stop.at(10.0)
    np.testing.assert_allclose(p, [1.0, 2.0])
    np.testing.assert_allclose(v, [0.6, -0.5])
    assert np.linalg.norm(a) <= U_BAR + 1e-12
    p, v, a = stop.at(10.0 + stop.duration_s + 0.5)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    np.testing.assert_array_equal(a, 0.0)
    np.testing.assert_allclose(p, stop.end_m)
    np.testing.assert_allclose(stop.end_m, [1.0 + 0.6 * 0.45, 2.0 - 0.5 * 0.45])
    # The velocity is the derivative of the position, all along.
    t = np.linspace(10.0, 11.0, 201)
    q = _path(stop, t)
    v_num = np.gradient(q, t, axis=0)
    v_ref = np.array([stop.at(float(x))[1] for x in t])
    np.testing.assert_allclose(v_num[1:-1], v_ref[1:-1], atol=2e-3)


def test_a_measured_speed_above_v_bar_stops_from_v_bar() -> None:
    stop = StopProfile.begin(0.0, [0.0, 0.0], [1.2, 0.0], V_BAR, U_BAR)
    _, v, a = stop.at(0.0)
    np.testing.assert_allclose(v, [V_BAR, 0.0])
    assert np.linalg.norm(a) == pytest.approx(U_BAR)


@pytest.mark.parametrize(
    ("position", "velocity"), [([np.nan, 0.0], [0.0, 0.0]), ([0.0, 0.0], [np.inf, 0.0])]
)
def test_a_stop_from_a_non_finite_state_is_refused(
    position: list[float], velocity: list[float]
) -> None:
    with pytest.raises(ValueError, match="finite"):
        StopProfile.begin(0.0, position, velocity, V_BAR, U_BAR)


def test_a_pair_braking_together_closes_in_no_more_than_flying_on_for_t_over_2() -> None:
    # One behind the other, the one behind faster: the worst case for separate stops.
    lead = StopProfile.begin(0.0, [1.6, 0.0], [0.2, 0.0], V_BAR, U_BAR)
    tail = StopProfile.begin(0.0, [0.0, 0.0], [0.9, 0.0], V_BAR, U_BAR)
    t = np.linspace(0.0, 2.0, 401)
    gap = np.linalg.norm(_path(lead, t) - _path(tail, t), axis=1)
    # Relative motion on the straight segment q_ij + v_ij s, s <= T/2: the gap shrinks
    # by (0.9 - 0.2) * 0.45 m and not more.
    assert gap.min() == pytest.approx(1.6 - 0.7 * 0.45, abs=1e-9)
    # Each braking at ū on its own would have closed in by (0.9² - 0.2²)/2ū = 0.385 m.
    separate = 1.6 - (0.9**2 - 0.2**2) / (2 * U_BAR)
    assert gap.min() > separate + 0.06


def test_a_flock_braking_together_keeps_its_shape_on_the_common_clock() -> None:
    rng = np.random.default_rng(3)
    p0 = rng.uniform(-3.0, 3.0, (6, 2))
    v0 = rng.uniform(-0.6, 0.6, (6, 2))
    stops = [StopProfile.begin(5.0, p, v, V_BAR, U_BAR) for p, v in zip(p0, v0, strict=True)]
    for t in (5.1, 5.4, 5.8, 7.0):
        q = np.array([s.at(t)[0] for s in stops])
        tau = min(t - 5.0, V_BAR / U_BAR)
        s_t = tau - tau**2 / (2 * V_BAR / U_BAR)
        # Every pair's relative position is the one of flying on for s(t) seconds.
        np.testing.assert_allclose(
            q[:, None] - q[None], (p0 + v0 * s_t)[:, None] - (p0 + v0 * s_t)[None]
        )
