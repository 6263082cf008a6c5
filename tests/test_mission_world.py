"""The mission's [world] table: a geodetic origin or an anchor vehicle, strictly checked."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from groundstation.errors import ConfigError
from groundstation.geodesy import GeodeticPoint
from groundstation.missions import DEFAULT_START_TOLERANCE_M, mission_from_mapping

ROOT = Path(__file__).resolve().parents[1]


def _example(name: str = "sitl-4.toml") -> dict:
    return tomllib.loads((ROOT / "examples" / name).read_text())


def _refused(data: dict, key: str, words: str = "") -> ConfigError:
    with pytest.raises(ConfigError) as info:
        mission_from_mapping(data, "mission.toml")
    err = info.value
    assert (err.path, err.key) == ("mission.toml", key), str(err)
    assert words in err.reason, err.reason
    return err


def test_without_a_world_table_the_first_vehicle_anchors_the_world() -> None:
    world = mission_from_mapping(_example(), "m.toml").world
    assert world.origin is None
    assert world.anchor == "v1"
    assert world.share_origin is True
    assert world.start_tolerance_m == DEFAULT_START_TOLERANCE_M


def test_a_geodetic_origin() -> None:
    data = _example()
    data["world"] = {
        "origin_lla": [47.397742, 8.545594, 488.0],
        "share_origin": False,
        "start_tolerance_m": 0.5,
    }
    world = mission_from_mapping(data, "m.toml").world
    assert world.origin == GeodeticPoint(47.397742, 8.545594, 488.0)
    assert world.anchor is None
    assert world.share_origin is False
    assert world.start_tolerance_m == 0.5


def test_an_anchor_vehicle() -> None:
    data = _example()
    data["world"] = {"anchor": "v3"}
    world = mission_from_mapping(data, "m.toml").world
    assert (world.origin, world.anchor) == (None, "v3")


@pytest.mark.parametrize(
    ("world", "key", "words"),
    [
        ({"origin": [1.0, 2.0, 3.0]}, "world.origin", "unknown key"),
        ({"origin_lla": [1.0, 2.0]}, "world.origin_lla", "3"),
        ({"origin_lla": [91.0, 2.0, 3.0]}, "world.origin_lla", "latitude_deg"),
        ({"origin_lla": [1.0, 200.0, 3.0]}, "world.origin_lla", "longitude_deg"),
        ({"origin_lla": [1.0, 2.0, 1.0e6]}, "world.origin_lla", "altitude_amsl_m"),
        ({"origin_lla": "47.4, 8.5, 488"}, "world.origin_lla", ""),
        ({"origin_lla": [1.0, 2.0, 3.0], "anchor": "v1"}, "world", "not both"),
        ({"anchor": "v9"}, "world.anchor", "not a vehicle"),
        ({"anchor": 1}, "world.anchor", "string"),
        ({"share_origin": "yes"}, "world.share_origin", ""),
        ({"start_tolerance_m": 0.0}, "world.start_tolerance_m", "> 0"),
        ({"start_tolerance_m": -1.0}, "world.start_tolerance_m", "> 0"),
        ({"start_tolerance_m": "1 m"}, "world.start_tolerance_m", ""),
    ],
)
def test_mistakes_in_the_world_table_are_refused(world: dict, key: str, words: str) -> None:
    data = _example()
    data["world"] = world
    _refused(data, key, words)


def test_the_world_table_must_be_a_table() -> None:
    data = _example()
    data["world"] = [1, 2]
    _refused(data, "world")


def test_a_mocap_world_refuses_an_anchor_and_has_no_default_one() -> None:
    data = _example("experiment-cf.toml")
    assert mission_from_mapping(data, "m.toml").world.anchor is None
    data["world"] = {"anchor": data["vehicles"][0]["id"]}
    _refused(data, "world.anchor", "mocap frame")


def test_a_crazyflie_cannot_anchor_the_world() -> None:
    data = _example("experiment-cf.toml")
    data["mission"]["pose_source"] = "mavlink"
    data["world"] = {"anchor": data["vehicles"][0]["id"]}
    _refused(data, "world.anchor", "no EKF origin")
