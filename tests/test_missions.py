"""Mission files: strict loading, refusal of mistakes before anything connects."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from bridges.kinds import bridge_kind
from groundstation.errors import ConfigError
from groundstation.missions import (
    load_mission,
    mission_from_mapping,
    velocity_lead,
)
from groundstation.safety.monitors import Action

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.toml"))


def _example(name: str = "sitl-4.toml") -> dict:
    return tomllib.loads((ROOT / "examples" / name).read_text())


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_every_example_mission_loads(path: Path) -> None:
    m = load_mission(path)
    assert m.vehicles and m.fence is not None
    assert m.sequence[0].action == "connect"
    for v in m.vehicles:
        assert m.fence.contains(np.array([*v.start_enu_m, 0.0]))


def _refused(data: dict, key: str, words: str = "") -> ConfigError:
    with pytest.raises(ConfigError) as info:
        mission_from_mapping(data, "mission.toml")
    err = info.value
    assert err.path == "mission.toml"
    assert err.key == key, str(err)
    assert words in err.reason
    return err


def test_an_unknown_key_is_refused_with_its_dotted_name() -> None:
    data = _example()
    data["flock"]["horizn"] = 10
    _refused(data, "flock.horizn", "unknown key")
    data = _example()
    data["vehicles"][2]["adress"] = "x"
    _refused(data, "vehicles[2].adress", "unknown key")
    data = _example()
    data["interlocks"]["actions"] = {"geofence": "explode"}
    _refused(data, "interlocks.actions.geofence", "one of")


def test_a_vehicle_without_an_address_is_refused() -> None:
    data = _example()
    del data["vehicles"][1]["address"]
    _refused(data, "vehicles[1].address", "missing")


def test_a_fence_that_does_not_contain_the_start_poses_is_refused() -> None:
    data = _example()
    data["geofence"]["min_m"] = [2.0, -8.0]  # v1 stands at x = 0
    err = _refused(data, "vehicles[0].start_m", "outside the geofence")
    assert "v1" in str(err)


def test_a_takeoff_above_the_fence_is_refused() -> None:
    data = _example()
    data["sequence"][3]["altitude_m"] = 8.0
    _refused(data, "sequence[3].altitude_m", "outside the fence")


def test_wrong_types_and_impossible_values_are_refused() -> None:
    data = _example()
    data["vehicles"][0]["sysid"] = "one"
    _refused(data, "vehicles[0].sysid", "integer")
    data = _example()
    data["flock"]["r_comm_m"] = 1.0
    _refused(data, "flock.r_comm_m", "exceed")
    data = _example()
    data["vehicles"][1]["start_m"] = [0.5, 0.0]
    _refused(data, "vehicles[1].start_m", "closer than")
    data = _example()
    data["vehicles"][1]["id"] = "v1"
    _refused(data, "vehicles[1].id", "also")
    data = _example()
    data["mission"]["setpoint_rate_hz"] = 2.0
    _refused(data, "mission.setpoint_rate_hz", "[10, 200]")
    data = _example()
    data["mission"]["controller_processes"] = -1
    _refused(data, "mission.controller_processes", "[0, 64]")
    data["mission"]["controller_processes"] = 2.0
    _refused(data, "mission.controller_processes", "integer")
    data = _example()
    data["flock"]["dim"] = 3
    _refused(data, "flock.dim", "2")


def test_a_controller_timeout_longer_than_half_the_plan_is_refused() -> None:
    data = _example()  # H = 10, T_s = 0.1 s: a late vehicle may fly 0.5 s of its plan
    data["interlocks"]["controller_timeout_s"] = 0.5
    mission_from_mapping(data, "mission.toml")
    data["interlocks"]["controller_timeout_s"] = 0.8
    _refused(data, "interlocks.controller_timeout_s", "half the plan")


def test_the_experiment_avoids_uncoordinated_mates_and_the_option_is_typed() -> None:
    assert load_mission(ROOT / "examples" / "experiment-cf.toml").admm.avoid_uncoordinated
    assert not mission_from_mapping(_example(), "m.toml").admm.avoid_uncoordinated
    data = _example()
    data["admm"]["avoid_uncoordinated"] = "yes"
    _refused(data, "admm.avoid_uncoordinated", "bool")


def test_the_sequence_must_make_sense() -> None:
    data = _example()
    data["sequence"] = [{"action": "connect"}, {"action": "takeoff", "altitude_m": 2.0}]
    _refused(data, "sequence[1].action", "needs arm")
    data = _example()
    data["sequence"][4]["altitude_m"] = 2.0
    _refused(data, "sequence[4].altitude_m", "only for action = takeoff")
    data = _example()
    data["sequence"][0]["action"] = "fly"
    _refused(data, "sequence[0].action", "one of")


def test_interlock_actions_override_the_defaults() -> None:
    data = _example()
    data["interlocks"]["actions"] = {"battery_low": "land", "pose_loss": "brake"}
    m = mission_from_mapping(data, "m.toml")
    assert m.interlocks.actions["battery_low"] == Action.LAND
    assert m.interlocks.actions["pose_loss"] == Action.BRAKE
    assert m.interlocks.actions["estop"] == Action.LAND  # untouched default


def test_signing_key_from_hex_and_from_file(tmp_path: Path) -> None:
    data = _example()
    data["signing"] = {"key_hex": "ab" * 32}
    assert mission_from_mapping(data, "m.toml").signing_key == bytes([0xAB]) * 32
    data["signing"] = {"key_hex": "abc"}
    _refused(data, "signing.key_hex", "64 hex")
    key = tmp_path / "key.bin"
    key.write_bytes(bytes(range(32)))
    mission = tmp_path / "m.toml"
    text = (ROOT / "examples" / "sitl-4.toml").read_text() + '\n[signing]\nkey_file = "key.bin"\n'
    mission.write_text(text)
    assert load_mission(mission).signing_key == bytes(range(32))
    data["signing"] = {"key_file": str(tmp_path / "missing")}
    _refused(data, "signing.key_file", "cannot read")


def test_reference_follows_waypoints_at_the_reference_speed() -> None:
    data = _example()
    data["reference"] = {
        "position_m": [0.0, 0.0],
        "velocity_mps": [0.5, 0.0],
        "waypoints_m": [[2.0, 0.0], [2.0, 1.0]],
    }
    plan = mission_from_mapping(data, "m.toml").reference
    r = plan.at(2.0)
    np.testing.assert_allclose(r.position_m, [1.0, 0.0])
    np.testing.assert_allclose(r.velocity_mps, [0.5, 0.0])
    r = plan.at(5.0)  # 2 m along the first leg, then 0.5 m up the second
    np.testing.assert_allclose(r.position_m, [2.0, 0.5])
    np.testing.assert_allclose(r.velocity_mps, [0.0, 0.5])
    r = plan.at(100.0)
    np.testing.assert_allclose(r.position_m, [2.0, 1.0])
    np.testing.assert_allclose(r.velocity_mps, [0.0, 0.0])


def test_an_unreadable_or_broken_file_names_itself(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_mission(tmp_path / "none.toml")
    assert info.value.key == "<file>"
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission\n")
    with pytest.raises(ConfigError) as info:
        load_mission(bad)
    assert info.value.key == "<toml>" and str(bad) in str(info.value)


def test_the_built_in_missions_are_the_examples() -> None:
    from groundstation.missions import builtin_missions

    builtin = ROOT / "groundstation" / "builtin_missions"
    for name in builtin_missions():
        assert (builtin / f"{name}.toml").read_text() == (
            ROOT / "examples" / f"{name}.toml"
        ).read_text(), name


def test_crazyflies_under_mocap_need_uris_and_a_mocap_table() -> None:
    data = tomllib.loads((ROOT / "examples" / "experiment-cf.toml").read_text())
    m = mission_from_mapping(data, "m.toml")
    assert m.settings.pose_source == "mocap" and m.mocap is not None
    assert [t.body for t in m.tracked_obstacles] == ["obstacle"]
    bad = tomllib.loads((ROOT / "examples" / "experiment-cf.toml").read_text())
    bad["vehicles"][0]["address"] = "udpout:127.0.0.1:14550"
    _refused(bad, "vehicles[0].address", "URI")
    bad = tomllib.loads((ROOT / "examples" / "experiment-cf.toml").read_text())
    del bad["mocap"]
    _refused(bad, "mocap", "missing")
    bad = tomllib.loads((ROOT / "examples" / "experiment-cf.toml").read_text())
    bad["mocap"]["system"] = "kinect"
    _refused(bad, "mocap.system", "one of")
    bad = tomllib.loads((ROOT / "examples" / "experiment-cf.toml").read_text())
    bad["vehicles"][1]["body"] = "cf1"
    _refused(bad, "obstacles", "distinct")


def test_a_vehicles_response_delay_defaults_by_autopilot_and_is_checked() -> None:
    data = _example()
    data["vehicles"][1]["autopilot"] = "px4"
    data["vehicles"][2]["response_delay_s"] = 0.35
    m = mission_from_mapping(data, "mission.toml")
    delays = [v.response_delay_s for v in m.vehicles]
    mavlink = bridge_kind("mavlink")
    assert delays[:3] == [mavlink.delay_for("ardupilot"), mavlink.delay_for("px4"), 0.35]
    assert delays[0] == 0.2 and delays[1] == 0.0  # docs/autopilots.md's measured dead times
    for bad in (-0.1, 1.5, float("nan")):
        data = _example()
        data["vehicles"][0]["response_delay_s"] = bad
        _refused(data, "vehicles[0].response_delay_s")
    data = _example("experiment-cf.toml")
    assert all(v.response_delay_s == 0.0 for v in mission_from_mapping(data, "m").vehicles)


def test_the_velocity_target_lies_half_a_step_ahead_but_one_step_for_px4() -> None:
    data = _example()
    data["vehicles"][1]["autopilot"] = "px4"
    m = mission_from_mapping(data, "mission.toml")
    assert [velocity_lead(v) for v in m.vehicles[:2]] == [0.5, 1.0]
    cf = mission_from_mapping(_example("experiment-cf.toml"), "m")
    assert {velocity_lead(v) for v in cf.vehicles} == {0.5}
