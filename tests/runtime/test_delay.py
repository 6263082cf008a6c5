"""Delay compensation: the state a vehicle will be in when the next setpoint acts."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.runtime.delay import InputHistory


def _euler(p, v, t0, t1, accel_at, dt=1e-5):
    """A fine integration of the double integrator under ``accel_at(t)``."""
    p, v, t = np.array(p, float), np.array(v, float), t0
    while t < t1 - 1e-12:
        h = min(dt, t1 - t)
        a = accel_at(t)
        p, v, t = p + v * h + 0.5 * a * h * h, v + a * h, t + h
    return p, v


def test_nothing_sent_moves_on_at_the_measured_velocity() -> None:
    h = InputHistory(0.2)
    p, v = h.predict(np.array([1.0, 2.0]), np.array([0.5, -1.0]), 10.0, 10.3)
    assert np.allclose(p, [1.15, 1.7]) and np.allclose(v, [0.5, -1.0])
    p, v = h.predict(np.array([1.0, 2.0]), np.array([0.5, -1.0]), 10.0, 9.0)  # not back
    assert np.allclose(p, [1.0, 2.0])


def test_an_input_acts_a_dead_time_after_it_was_sent() -> None:
    h = InputHistory(0.2)
    h.record(0.0, np.array([1.0, 0.0]))
    h.record(0.1, np.array([0.0, 2.0]))
    h.record(0.25, np.array([-1.0, 0.0]))  # acts at 0.45, after the prediction's end
    assert np.allclose(h.acting(0.19), [0.0, 0.0])
    assert np.allclose(h.acting(0.2), [1.0, 0.0])
    assert np.allclose(h.acting(0.35), [0.0, 2.0])
    p0, v0 = np.array([0.0, 0.0]), np.array([0.3, 0.0])
    p, v = h.predict(p0, v0, 0.15, 0.4)
    sent = {0.0: [1.0, 0.0], 0.1: [0.0, 2.0], 0.25: [-1.0, 0.0]}

    def accel_at(t: float) -> np.ndarray:
        due = [np.array(a) for s, a in sent.items() if s + 0.2 <= t]
        return due[-1] if due else np.zeros(2)

    p_ref, v_ref = _euler(p0, v0, 0.15, 0.4, accel_at)
    assert np.allclose(p, p_ref, atol=1e-4) and np.allclose(v, v_ref, atol=1e-4)
    assert np.allclose(v, [0.3 + 0.1, 0.1 * 2.0])  # 0.1 s of the first, 0.1 s of the second


def test_without_a_dead_time_only_the_poses_age_is_made_up() -> None:
    h = InputHistory(0.0)
    h.record(5.0, np.array([0.0, 1.0]))
    p, v = h.predict(np.zeros(2), np.zeros(2), 5.0, 5.05)
    assert np.allclose(v, [0.0, 0.05]) and np.allclose(p, [0.0, 0.5 * 0.05**2])


def test_bad_delays_and_out_of_order_inputs_are_refused() -> None:
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="delay_s"):
            InputHistory(bad)
    h = InputHistory(0.1)
    h.record(1.0, np.zeros(2))
    with pytest.raises(ValueError, match="time order"):
        h.record(0.5, np.zeros(2))


def test_a_vehicle_no_longer_measured_coasts_until_its_last_input_took_hold() -> None:
    h = InputHistory(0.2)
    p0, v0 = np.array([0.0, 0.0]), np.array([0.2, 0.0])
    assert np.allclose(h.coast(p0, v0, 1.0, 5.0)[0], p0)  # nothing sent: where it was seen
    h.record(1.0, np.array([0.0, 0.5]))
    h.record(1.1, np.array([0.0, 0.0]))  # the last input: acts from 1.3 on
    p, v = h.coast(p0, v0, 1.0, 9.0)  # long after: it stops at 1.3, not at 9
    ref_p, ref_v = h.predict(p0, v0, 1.0, 1.3)
    assert np.allclose(p, ref_p) and np.allclose(v, ref_v)
    assert np.allclose(v, [0.2, 0.05])  # 0.1 s of 0.5 m/s², from 1.2 to 1.3
    p, _ = h.coast(p0, v0, 1.0, 1.25)  # sooner than that: up to now
    assert np.allclose(p, h.predict(p0, v0, 1.0, 1.25)[0])
