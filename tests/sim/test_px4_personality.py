"""The simulated autopilot's PX4 personality, stepped by hand.

What it must reproduce is what PX4 v1.16.2 SITL did when measured (docs/autopilots.md,
"px4-modes"): PX4 modes in HEARTBEAT, ESTIMATOR_STATUS 0x03ff at rest, OFFBOARD only with
a recent setpoint in flight, setpoints ignored outside OFFBOARD, an AMSL takeoff through
AUTO.TAKEOFF into AUTO.LOITER, the OFFBOARD loss failsafe, and landing then disarming.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from groundstation.errors import ConfigError
from sim.mavlink_vehicle import (
    DEFAULT_ORIGIN_ALT_M,
    PX4_DISARM_LAND_S,
    PX4_EST_AT_REST,
    PX4_EST_BOOTING,
    PX4_OFFBOARD_LOSS_S,
    PX4_TAKEOFF_ACCEPT_M,
    PX4_TAKEOFF_SPOOLUP_S,
    TYPE_MASK_VELOCITY,
    CopterMode,
    Px4Mode,
    SimVehicle,
    VehicleConfig,
)
from sim.sitl import build_fleet, build_parser
from tests.sim.test_mavlink_vehicle import CMD, CoreLink, _of, _setpoint, _texts

TEMPORARILY_REJECTED = CMD.MAV_RESULT_TEMPORARILY_REJECTED
ACCEPTED = CMD.MAV_RESULT_ACCEPTED


class Px4Link(CoreLink):
    """A station wired to a PX4 personality, speaking PX4's DO_SET_MODE."""

    def px4_mode(self, mode: Px4Mode) -> int:
        main, sub = mode.value
        return self.command(CMD.MAV_CMD_DO_SET_MODE, 1.0, float(main), float(sub))

    def hover_setpoint(self, north: float = 0.0, east: float = 0.0, down: float = 0.0) -> None:
        self.send(_setpoint(TYPE_MASK_VELOCITY, vel=(north, east, down)))

    def heartbeat_mode(self) -> int:
        return int(_of(self.log, "HEARTBEAT")[-1].custom_mode)

    def home_altitude_m(self) -> float:
        self.command(CMD.MAV_CMD_REQUEST_MESSAGE, float(CMD.MAVLINK_MSG_ID_HOME_POSITION))
        return _of(self.log, "HOME_POSITION")[-1].altitude / 1000.0


def _px4(**config: Any) -> Px4Link:
    config.setdefault("sysid", 1)
    config.setdefault("ready_after_s", 0.0)
    return Px4Link(SimVehicle(VehicleConfig(autopilot="px4", **config)))


def _streaming(link: Px4Link, down: float = 0.0) -> Any:
    return lambda: link.hover_setpoint(down=down)


def _armed_in_offboard(**config: Any) -> Px4Link:
    link = _px4(**config)
    link.run(0.5, _streaming(link))
    assert link.px4_mode(Px4Mode.OFFBOARD) == ACCEPTED
    assert link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == ACCEPTED
    return link


def _taken_off(height_m: float = 3.0, **config: Any) -> Px4Link:
    """Armed in OFFBOARD, AUTO.TAKEOFF to home + height, until AUTO.LOITER."""
    link = _armed_in_offboard(**config)
    amsl = link.home_altitude_m() + height_m
    nan = math.nan
    assert link.command(CMD.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, amsl) == ACCEPTED
    for _ in range(30):  # bounded: 15 s of vehicle time
        link.run(0.5, _streaming(link))
        if link.state.mode_name == "AUTO.LOITER":
            return link
    pytest.fail(f"never reached AUTO.LOITER: {link.state}")


def test_boots_like_px4_in_auto_loiter_with_estimator_status() -> None:
    link = _px4(ready_after_s=1.0)
    early = link.run(0.5)
    beat = _of(early, "HEARTBEAT")[-1]
    assert beat.autopilot == CMD.MAV_AUTOPILOT_PX4
    assert beat.custom_mode == Px4Mode.LOITER.custom_mode == 0x03040000  # as measured
    assert _of(early, "ESTIMATOR_STATUS")[-1].flags == PX4_EST_BOOTING
    assert not _of(early, "EKF_STATUS_REPORT")  # ArduPilot's report, not PX4's
    assert _of(early, "GPS_RAW_INT")[-1].fix_type < 3
    later = link.run(1.0)
    assert _of(later, "ESTIMATOR_STATUS")[-1].flags == PX4_EST_AT_REST == 0x03FF
    assert _of(later, "GPS_RAW_INT")[-1].fix_type == 3
    refused = link.command(
        CMD.MAV_CMD_SET_MESSAGE_INTERVAL, float(CMD.MAVLINK_MSG_ID_EKF_STATUS_REPORT), 5e5
    )
    assert refused == CMD.MAV_RESULT_FAILED
    assert link.state.mode_name == "AUTO.LOITER" and link.state.autopilot == "px4"


def test_arming_in_offboard_needs_setpoints_but_choosing_offboard_disarmed_does_not() -> None:
    link = _px4()
    link.run(0.2)
    assert link.px4_mode(Px4Mode.OFFBOARD) == ACCEPTED  # measured: disarmed, no setpoint
    assert link.heartbeat_mode() == Px4Mode.OFFBOARD.custom_mode
    assert link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == TEMPORARILY_REJECTED
    assert "Arming denied: Resolve system health failures firs" in _texts(link.log)
    link.run(0.2, _streaming(link))
    assert link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == ACCEPTED
    assert link.state.armed


def test_takeoff_is_amsl_through_auto_takeoff_into_auto_loiter_short_of_the_target() -> None:
    link = _armed_in_offboard()
    home = link.home_altitude_m()
    assert home == pytest.approx(DEFAULT_ORIGIN_ALT_M)
    nan = math.nan
    relative = (CMD.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, 3.0)
    assert link.command(*relative) == CMD.MAV_RESULT_DENIED  # 3 m AMSL: below home
    assert link.command(CMD.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, home + 3.0) == ACCEPTED
    assert link.state.mode_name == "AUTO.TAKEOFF"
    link.run(PX4_TAKEOFF_SPOOLUP_S - 0.1, _streaming(link, down=-2.0))
    assert link.state.position_ned_m[2] == 0.0  # still spooling up
    assert link.state.counts.setpoints_accepted == 0  # AUTO.TAKEOFF ignores them
    for _ in range(20):  # bounded: 10 s
        link.run(0.5)
        if link.state.mode_name == "AUTO.LOITER":
            break
    height = -link.state.position_ned_m[2]
    assert link.state.mode_name == "AUTO.LOITER"
    assert 3.0 - PX4_TAKEOFF_ACCEPT_M - 0.1 <= height < 3.0 - 0.3  # LOITER short of 3 m
    assert _of(link.log, "EXTENDED_SYS_STATE")[-1].landed_state in (2, 3)
    link.run(6.0)
    assert -link.state.position_ned_m[2] == pytest.approx(3.0, abs=0.05)  # LOITER climbs on
    assert _of(link.log, "EXTENDED_SYS_STATE")[-1].landed_state == 2  # IN_AIR
    assert "Takeoff detected" in _texts(link.log)


def test_home_is_set_again_at_arming_from_the_estimate() -> None:
    link = _px4(altitude_error_m=0.3)
    link.run(0.5, _streaming(link))
    before = link.home_altitude_m()
    link.px4_mode(Px4Mode.OFFBOARD)
    link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    after = link.home_altitude_m()
    assert after == pytest.approx(before)  # the same ground, estimated the same way
    home = _of(link.log, "HOME_POSITION")[-1]
    assert home.z == pytest.approx(-0.3)  # 0.3 m above the EKF origin, as estimated
    local = link.run(0.3)
    assert _of(local, "LOCAL_POSITION_NED")[-1].z == pytest.approx(-0.3)
    glob = _of(local, "GLOBAL_POSITION_INT")[-1]
    assert glob.relative_alt == 0  # above home
    assert (glob.alt - glob.relative_alt) / 1000.0 == pytest.approx(after)


def test_in_loiter_setpoints_are_ignored_and_offboard_needs_a_recent_one() -> None:
    link = _taken_off()
    link.run(2.0)  # no setpoints now: it holds
    before = link.state
    assert link.px4_mode(Px4Mode.OFFBOARD) == TEMPORARILY_REJECTED
    assert "Switching to Offboard is currently not available" in _texts(link.log)
    ignored = link.state.counts.setpoints_ignored_mode
    link.run(1.0, lambda: link.hover_setpoint(east=1.0))
    assert link.state.counts.setpoints_ignored_mode == ignored + 100
    assert link.state.position_ned_m[1] == pytest.approx(before.position_ned_m[1], abs=0.02)
    assert link.px4_mode(Px4Mode.OFFBOARD) == ACCEPTED  # setpoints came: offered now
    link.run(4.0, lambda: link.hover_setpoint(east=1.0))  # τ 0.94 s: 4 τ
    assert link.state.velocity_ned_mps[1] == pytest.approx(1.0, abs=0.05)
    assert link.state.mode_name == "OFFBOARD"


def test_offboard_loss_fails_safe_descends_lands_and_disarms() -> None:
    link = _taken_off()
    link.run(0.5, _streaming(link))
    assert link.px4_mode(Px4Mode.OFFBOARD) == ACCEPTED
    link.run(1.0, _streaming(link))
    link.run(PX4_OFFBOARD_LOSS_S - 0.05)
    assert link.state.mode_name == "OFFBOARD"
    link.run(0.1)
    assert link.state.mode_name == "POSCTL"
    assert "Failsafe activated" in _texts(link.log)
    assert link.heartbeat_mode() == Px4Mode.POSCTL.custom_mode
    link.run(1.0)
    assert link.state.velocity_ned_mps[2] == pytest.approx(0.7, abs=0.05)  # descending
    for _ in range(20):  # bounded: 10 s
        link.run(0.5)
        if link.state.landed:
            break
    assert "Landing detected" in _texts(link.log) and link.state.armed
    link.run(PX4_DISARM_LAND_S + 0.1)
    assert not link.state.armed
    assert "Disarmed by landing" in _texts(link.log)


def test_a_station_switching_it_out_of_offboard_leaves_it_in_loiter() -> None:
    link = _taken_off()
    link.run(0.3, _streaming(link))
    assert link.px4_mode(Px4Mode.OFFBOARD) == ACCEPTED
    link.run(0.5, _streaming(link))
    assert link.px4_mode(Px4Mode.LOITER) == ACCEPTED
    link.run(2.0, lambda: link.hover_setpoint(east=1.0))  # still streaming: ignored
    assert link.state.mode_name == "AUTO.LOITER"
    assert abs(link.state.velocity_ned_mps[1]) < 0.05
    assert link.state.mode is CopterMode.LOITER


def test_auto_land_lands_then_disarms_two_seconds_later() -> None:
    link = _taken_off(2.0)
    assert link.px4_mode(Px4Mode.LAND) == ACCEPTED
    for _ in range(30):  # bounded: 15 s
        link.run(0.5)
        if link.state.landed:
            break
    assert link.state.landed and link.state.armed
    link.run(PX4_DISARM_LAND_S + 0.1)
    assert not link.state.armed


def test_personality_config_and_arguments_are_strict() -> None:
    with pytest.raises(ConfigError, match="autopilot"):
        VehicleConfig(sysid=1, autopilot="inav")
    with pytest.raises(ConfigError, match="altitude_error_m"):
        VehicleConfig(sysid=1, altitude_error_m=math.nan)
    args = build_parser().parse_args(["--vehicles", "2", "--autopilot", "px4,ardupilot"])
    configs = build_fleet(args).configs  # not started: what it would simulate
    autopilots = [c.autopilot for c in configs]
    errors = [c.altitude_error_m for c in configs]
    assert autopilots == ["px4", "ardupilot"]
    assert errors == [0.3, 0.0]  # the PX4 home off its EKF origin, by default
    with pytest.raises(ConfigError, match="autopilot"):
        build_fleet(build_parser().parse_args(["--vehicles", "2", "--autopilot", "px4,px4,px4"]))


def test_offboard_takes_off_on_a_climbing_setpoint_without_a_takeoff_command() -> None:
    """As real PX4 SITL did for the dynamics experiment: armed in OFFBOARD on the ground,
    a setpoint that climbs lifts it; one that holds (vz = 0) leaves it on the ground."""
    link = _armed_in_offboard()
    link.run(1.0, _streaming(link))
    assert link.state.position_ned_m[2] == 0.0 and link.state.armed
    link.run(3.0, _streaming(link, down=-1.0))
    assert link.state.position_ned_m[2] < -1.5
    assert "Takeoff detected" in _texts(link.log)
    assert link.state.mode_name == "OFFBOARD" and link.state.armed
