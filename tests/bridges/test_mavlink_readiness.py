"""Each autopilot read in its own terms: estimator flags by name, GPS fix, the takeoff.

The flag values are the ones measured on the real stacks (docs/autopilots.md,
"px4-modes"): ArduCopter 4.7 SITL reports EKF_STATUS_REPORT 0x00a7 for ~35 s after a
cold start and 0x033f once "EKF3 IMU0 is using GPS"; PX4 v1.16 SITL reports
ESTIMATOR_STATUS 0x03ff healthy at rest (constant-position bit set) and 0x037f in flight.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest

from bridges.base import BridgeError
from bridges.mavlink import MavlinkBridge, codec
from bridges.mavlink.modes import px4_custom_mode
from tests.bridges.test_mavlink_bridge import (
    MAV_AUTOPILOT_PX4,
    FakeVehicle,
    make_bridge,
    wait_until,
)

AP_COLD = 0x00A7  # ArduCopter 4.7 SITL before "EKF3 IMU0 is using GPS"
AP_READY = 0x033F
PX4_AT_REST = 0x03FF
PX4_FLYING = 0x037F
PX4_BOOTING = 0x00A4


# ---- the flags, by name (pure) ----------------------------------------------------------


def test_arducopter_cold_start_flags_name_what_is_missing() -> None:
    problems = codec.estimator_problems(AP_COLD, "ardupilot")
    assert problems == (
        "EKF: no relative horizontal position",
        "EKF: no absolute horizontal position",
        "EKF: constant-position mode (no position aiding)",
    )
    assert codec.estimator_problems(AP_READY, "ardupilot") == ()
    assert codec.estimator_problems(AP_READY | 0x400, "ardupilot") == ("EKF: not initialised yet",)
    assert codec.estimator_problems(AP_READY | 0x8000, "ardupilot") == ("EKF: GPS glitching",)


def test_px4_at_rest_is_ready_although_its_constant_position_bit_is_set() -> None:
    assert PX4_AT_REST & codec.EKF_CONST_POS_MODE
    assert codec.ekf_ready(PX4_AT_REST, "px4")
    assert codec.ekf_ready(PX4_FLYING, "px4")
    # The same bits read as ArduPilot's: constant-position mode, and 1024 "uninitialised".
    assert not codec.ekf_ready(PX4_AT_REST, "ardupilot")
    assert codec.estimator_problems(PX4_AT_REST | 0x400, "px4") == ("EKF: GPS glitch",)
    assert codec.estimator_problems(PX4_FLYING | 0x800, "px4") == ("EKF: bad accelerometer data",)
    assert codec.estimator_problems(PX4_BOOTING, "px4") == (
        "EKF: no attitude",
        "EKF: no horizontal velocity",
        "EKF: no relative horizontal position",
        "EKF: no absolute horizontal position",
    )
    with pytest.raises(ValueError, match="autopilot"):
        codec.estimator_problems(AP_READY, "inav")


@pytest.mark.parametrize(
    ("fix_type", "satellites", "expected"),
    [
        (0, 0, None),  # no GPS at all (external navigation): not the GPS's problem
        (1, 3, "GPS: no fix, 3 satellites"),
        (2, 255, "GPS: 2D fix"),
        (3, 10, None),
        (6, 10, None),  # RTK fixed, as ArduCopter SITL reports
    ],
)
def test_gps_fix_problem(fix_type: int, satellites: int, expected: str | None) -> None:
    assert codec.gps_fix_problem(fix_type, satellites) == expected


def test_landed_state_takeoff_is_the_autopilots_own_climb() -> None:
    assert codec.taking_off_from_state(3)
    assert not codec.taking_off_from_state(2)  # IN_AIR: its takeoff has ended
    assert not codec.taking_off_from_state(1)


# ---- the bridge -------------------------------------------------------------------------


@pytest.fixture
def copter() -> Iterator[FakeVehicle]:
    fake = FakeVehicle()
    yield fake
    fake.close()


@pytest.fixture
def copter_bridge(copter: FakeVehicle) -> Iterator[MavlinkBridge]:
    b = make_bridge(copter)
    b.connect(3.0)
    yield b
    b.close()


@pytest.fixture
def px4() -> Iterator[FakeVehicle]:
    fake = FakeVehicle(autopilot=MAV_AUTOPILOT_PX4)
    fake.custom_mode = px4_custom_mode(4, 3)  # AUTO.LOITER, as PX4 boots
    yield fake
    fake.close()


@pytest.fixture
def px4_bridge(px4: FakeVehicle) -> Iterator[MavlinkBridge]:
    b = make_bridge(px4, autopilot="px4")
    b.connect(3.0)
    yield b
    b.close()


def test_a_healthy_px4_at_rest_is_ready(px4: FakeVehicle, px4_bridge: MavlinkBridge) -> None:
    px4.send(px4.tx.estimator_status_encode(0, PX4_AT_REST, 0, 0, 0, 0, 0, 0, 0, 0))
    px4.local_position(0.0, 0.0, 0.0)
    wait_until(lambda: px4_bridge.telemetry().ready, 1.0, "ready from ESTIMATOR_STATUS")
    px4.local_position(0.0, 0.0, 0.0)
    px4_bridge.wait_ready(1.0)
    assert px4_bridge.telemetry().not_ready == ()
    px4.send(px4.tx.estimator_status_encode(0, PX4_AT_REST | 0x400, 0, 0, 0, 0, 0, 0, 0, 0))
    wait_until(lambda: not px4_bridge.telemetry().ready, 1.0, "a GPS glitch")
    assert "EKF: GPS glitch" in px4_bridge.telemetry().not_ready


def test_not_ready_names_the_flags_and_the_gps_and_so_does_the_timeout(
    copter: FakeVehicle, copter_bridge: MavlinkBridge
) -> None:
    vehicle, bridge = copter, copter_bridge
    tx = vehicle.tx
    vehicle.send(tx.ekf_status_report_encode(AP_COLD, 0, 0, 0, 0, 0))
    vehicle.send(tx.gps_raw_int_encode(0, 1, 0, 0, 0, 9999, 9999, 0, 0, 3))
    wait_until(lambda: bridge.stats().ekf_flags == AP_COLD, 1.0, "the flags")
    wait_until(
        lambda: "GPS: no fix, 3 satellites" in bridge.telemetry().not_ready, 1.0, "the GPS fix"
    )
    lacking = bridge.telemetry().not_ready
    assert "EKF: no absolute horizontal position" in lacking
    assert "EKF: constant-position mode (no position aiding)" in lacking
    with pytest.raises(BridgeError) as error:
        bridge.wait_ready(0.3)
    text = str(error.value)
    assert "not ready after 0.3 s" in text
    assert "EKF: no absolute horizontal position" in text
    assert "GPS: no fix, 3 satellites" in text
    assert "EKF flags 0x00a7" in text
    # With a position the GPS no longer matters (it may be a mocap-fed vehicle indoors).
    vehicle.send(tx.ekf_status_report_encode(AP_READY, 0, 0, 0, 0, 0))
    vehicle.local_position(0.0, 0.0, 0.0)
    wait_until(lambda: bridge.telemetry().not_ready == (), 1.0, "nothing missing")


def test_taking_off_follows_px4_auto_takeoff_and_the_landed_state(
    px4: FakeVehicle, px4_bridge: MavlinkBridge
) -> None:
    assert not px4_bridge.telemetry().taking_off
    px4.custom_mode = px4_custom_mode(4, 2)  # AUTO.TAKEOFF
    wait_until(lambda: px4_bridge.telemetry().taking_off, 1.0, "AUTO.TAKEOFF")
    assert px4_bridge.telemetry().mode_name == "AUTO.TAKEOFF"
    px4.custom_mode = px4_custom_mode(4, 3)  # AUTO.LOITER: PX4 calls its takeoff done
    wait_until(lambda: not px4_bridge.telemetry().taking_off, 1.0, "AUTO.LOITER")
    px4.send(px4.tx.extended_sys_state_encode(0, 3))  # landed_state TAKEOFF
    wait_until(lambda: px4_bridge.telemetry().taking_off, 1.0, "landed_state TAKEOFF")
    px4.send(px4.tx.extended_sys_state_encode(0, 2))  # IN_AIR
    wait_until(lambda: not px4_bridge.telemetry().taking_off, 1.0, "landed_state IN_AIR")


def test_px4_takeoff_altitude_is_home_plus_height_from_after_arming(
    px4: FakeVehicle, px4_bridge: MavlinkBridge
) -> None:
    """PX4 sets its home again at arming: a GLOBAL_POSITION_INT from before is stale."""
    px4.send(px4.tx.global_position_int_encode(0, 0, 0, 490_000, 0, 0, 0, 0, 0))
    wait_until(lambda: px4_bridge.stats().home_altitude_amsl_m == 490.0, 1.0, "home altitude")
    px4.armed = True
    wait_until(lambda: px4_bridge.stats().armed_since_s is not None, 1.0, "armed")
    with pytest.raises(BridgeError, match="since arming"):
        px4_bridge.takeoff(3.0, 0.3)  # only the home from before arming
    assert not px4.commands(22)
    # Home re-set 0.3 m lower at arming: alt - relative_alt = 489.7 m.
    px4.send(px4.tx.global_position_int_encode(0, 0, 0, 489_750, 50, 0, 0, 0, 0))
    px4_bridge.takeoff(3.0, 1.0)
    (takeoff,) = px4.commands(22)
    assert takeoff.param7 == pytest.approx(489.7 + 3.0)
    assert math.isnan(takeoff.param1) and math.isnan(takeoff.param4)
