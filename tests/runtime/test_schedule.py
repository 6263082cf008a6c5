"""The cycle schedule: absolute, dropping lost time, phase-locked to the poses."""

from __future__ import annotations

import pytest

from groundstation.runtime.cycle import MOCAP_POSE_GUARD_S, POSE_GUARD_S, next_cycle_start

T = 0.1


def test_without_poses_the_schedule_is_absolute() -> None:
    assert next_cycle_start(1.0, 0.93, T) == 1.0
    # Overran: start at once with a full period, rather than catch up on the schedule
    # with less (which would make the next step late too).
    assert next_cycle_start(1.0, 1.05, T) == 1.05
    assert next_cycle_start(1.0, 1.25, T) == 1.25


def test_the_next_cycle_starts_just_after_the_next_poses_arrive() -> None:
    # Poses arrived 23 ms before this cycle started at 0.90: the next set is due at
    # 0.977 + 0.1, so the next cycle starts then (plus the guard), not at 1.0.
    start = next_cycle_start(1.0, 0.93, T, newest_pose_s=0.877)
    assert start == pytest.approx(0.977 + POSE_GUARD_S)


@pytest.mark.parametrize(
    ("period_pose", "guard"),
    [(1.0 / 30.0, POSE_GUARD_S), (1.0 / 100.0, MOCAP_POSE_GUARD_S)],  # MAVLink 30 Hz, mocap
)
def test_cycles_that_follow_the_schedule_lock_onto_a_periodic_stream(period_pose, guard) -> None:
    offset = 0.0123  # the stream's phase against the station's clock
    arrivals = [offset + j * period_pose for j in range(int(7.0 / period_pose))]  # 7 s
    next_s, ages = 0.0, []
    for _ in range(60):
        now = next_s
        newest = max(a for a in arrivals if a <= now) if now >= arrivals[0] else None
        if newest is not None:
            ages.append(now - newest)
        next_s = next_cycle_start(now + T, now + 0.03, T, newest, guard)
    assert max(ages[:2]) > guard + 1e-3  # unlocked at first
    assert all(age == pytest.approx(guard, abs=1e-9) for age in ages[2:])


def test_no_phase_shift_beyond_half_a_period_or_into_the_cycle() -> None:
    assert next_cycle_start(1.0, 0.93, T, newest_pose_s=0.5) == 1.0  # stale poses
    assert next_cycle_start(1.0, 0.99, T, newest_pose_s=0.85) == 1.0  # before the end
    assert next_cycle_start(1.0, 1.02, T, newest_pose_s=0.9) == 1.02  # overran: no lock
