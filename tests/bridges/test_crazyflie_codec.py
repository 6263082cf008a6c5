"""The Crazyflie bridge's pure conversions: frames, setpoints, supervisor bits, poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridges.base import Setpoint, SetpointKind
from bridges.crazyflie import codec

finite = st.floats(-50.0, 50.0, allow_nan=False)


@given(st.tuples(finite, finite, finite), st.tuples(finite, finite, finite))
def test_frame_offset_round_trips(position: tuple[float, ...], offset: tuple[float, ...]) -> None:
    off = codec.frame_offset(offset)
    p = np.array(position)
    world = codec.world_from_cf(p, off)
    np.testing.assert_allclose(world - off, p, atol=1e-9)
    np.testing.assert_allclose(codec.cf_from_world(world, off), p, atol=1e-9)


def test_frame_offset_rejects_bad_values() -> None:
    with pytest.raises(ValueError):
        codec.frame_offset([0.0, math.nan, 0.0])
    with pytest.raises(ValueError):
        codec.frame_offset([0.0, 1.0])


def test_velocity_setpoint_is_a_velocity_world_packet_with_a_yaw_rate() -> None:
    sp = Setpoint(SetpointKind.VELOCITY, [0.3, -0.2, 0.1], [0.0, 0.0, 0.0], yaw_enu_rad=0.5)
    wire = codec.setpoint_to_wire(
        sp,
        estimate_cf_m=None,
        estimate_velocity_mps=None,
        estimate_age_s=0.0,
        yaw_rad=0.0,
        yaw_gain_per_s=2.0,
        max_yaw_rate_dps=90.0,
    )
    assert isinstance(wire, codec.VelocityWorldCommand)
    assert (wire.vx_mps, wire.vy_mps, wire.vz_mps) == pytest.approx((0.3, -0.2, 0.1))
    assert wire.yaw_rate_dps == pytest.approx(math.degrees(1.0))  # 2/s × 0.5 rad


def test_yaw_rate_takes_the_short_way_and_is_clamped() -> None:
    assert codec.yaw_rate_command(-3.0, 3.0, 1.0, 1000.0) > 0.0  # across ±π
    assert codec.yaw_rate_command(3.0, 0.0, 10.0, 45.0) == 45.0
    assert codec.yaw_rate_command(None, 0.0, 10.0, 45.0) == 0.0


def test_accel_setpoints_become_full_state_ahead_of_the_estimate() -> None:
    sp = Setpoint(SetpointKind.VELOCITY_ACCEL, [0.5, 0.0, 0.0], [0.2, 0.0, -0.1])
    wire = codec.setpoint_to_wire(
        sp,
        estimate_cf_m=np.array([1.0, 2.0, 0.5]),
        estimate_velocity_mps=np.array([0.4, 0.0, 0.0]),
        estimate_age_s=0.05,
        yaw_rad=math.pi / 2,
        yaw_gain_per_s=2.0,
        max_yaw_rate_dps=90.0,
    )
    assert isinstance(wire, codec.FullStateCommand)
    assert wire.position_m == pytest.approx((1.02, 2.0, 0.5))
    assert wire.velocity_mps == pytest.approx((0.5, 0.0, 0.0))
    assert wire.accel_mps2 == pytest.approx((0.2, 0.0, -0.1))
    _, _, z, w = wire.orientation_xyzw  # keeps the current heading
    assert math.atan2(2 * w * z, 1 - 2 * z * z) == pytest.approx(math.pi / 2)
    with pytest.raises(ValueError, match="estimate"):
        codec.setpoint_to_wire(
            sp,
            estimate_cf_m=None,
            estimate_velocity_mps=None,
            estimate_age_s=0.0,
            yaw_rad=None,
            yaw_gain_per_s=1.0,
            max_yaw_rate_dps=1.0,
        )


@pytest.mark.parametrize(
    "setpoint",
    [
        Setpoint(SetpointKind.VELOCITY, [math.inf, 0, 0], [0, 0, 0]),
        Setpoint(SetpointKind.VELOCITY, [1e39, 0, 0], [0, 0, 0]),
        Setpoint(SetpointKind.ACCEL, [0, 0, 0], [0, 33.0, 0]),
        Setpoint(SetpointKind.VELOCITY_ACCEL, [0, 0, -32.8], [0, 0, 0]),
    ],
)
def test_unencodable_setpoints_raise(setpoint: Setpoint) -> None:
    with pytest.raises(ValueError):
        codec.check_setpoint(setpoint)


def test_supervisor_bits_decode_by_name() -> None:
    state = codec.SupervisorState((1 << 1) | (1 << 4) | (1 << 8))
    assert state.armed and state.flying and state.hl_active
    assert not (state.can_be_armed or state.locked or state.crashed)
    assert state.describe() == "armed, flying, high-level active"
    assert codec.SupervisorState(0).describe() == "none"


def test_pose_from_state_applies_the_offset_and_rejects_nan() -> None:
    values = {
        f"stateEstimate.{k}": v
        for k, v in zip(
            ("x", "y", "z", "vx", "vy", "vz"), (1.0, 2.0, 0.5, 0.1, 0.0, -0.1), strict=True
        )
    }
    pose = codec.pose_from_state(
        values, yaw_deg=90.0, offset_m=codec.frame_offset([1, 0, 0]), time_s=3.0
    )
    assert pose is not None
    np.testing.assert_allclose(pose.position_enu_m, [2.0, 2.0, 0.5])
    np.testing.assert_allclose(pose.velocity_enu_mps, [0.1, 0.0, -0.1])
    assert pose.yaw_enu_rad == pytest.approx(math.pi / 2) and pose.source == "crazyflie"
    values["stateEstimate.vx"] = math.nan
    assert codec.pose_from_state(values, yaw_deg=None, offset_m=np.zeros(3), time_s=0.0) is None
    del values["stateEstimate.x"]
    assert codec.pose_from_state(values, yaw_deg=None, offset_m=np.zeros(3), time_s=0.0) is None


def test_battery_fraction_is_clamped() -> None:
    assert codec.battery_fraction(55) == pytest.approx(0.55)
    assert codec.battery_fraction(130) == 1.0
    assert codec.battery_fraction(None) is None
