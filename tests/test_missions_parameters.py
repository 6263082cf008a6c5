"""The [parameters] tables and [signing] install: strict like every other table."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from groundstation.errors import ConfigError
from groundstation.missions import load_mission, mission_from_mapping
from groundstation.safety.preflight import ParameterRequirements, ParameterRule

ROOT = Path(__file__).resolve().parents[1]

PARAMETERS = """
[parameters]
timeout_s = 3.0

[parameters.ardupilot]
FS_GCS_ENABLE = 5
GUID_TIMEOUT = { max = 3.0 }
WPNAV_ACCEL = { min = 200, max = 500 }
FENCE_ACTION = { one_of = [2, 4] }

[parameters.px4]
COM_OBL_RC_ACT = { one_of = [4, 5] }
COM_OF_LOSS_T = 0.5
"""


def _example_text() -> str:
    """examples/sitl-4.toml without its own [parameters.ardupilot] table."""
    text = (ROOT / "examples" / "sitl-4.toml").read_text()
    start = text.index("[parameters.ardupilot]")
    end = text.index("[[vehicles]]", start)
    return text[:start] + text[end:]


def _example() -> dict[str, Any]:
    return tomllib.loads(_example_text())


def test_the_example_requires_what_the_flock_relies_on() -> None:
    rules = load_mission(ROOT / "examples" / "sitl-4.toml").parameters.ardupilot
    assert ParameterRule("GUID_OPTIONS", equals=16.0) in rules
    assert ParameterRule("GUID_TIMEOUT", maximum=0.5) in rules


def _refused(data: dict[str, Any], key: str, words: str = "") -> None:
    with pytest.raises(ConfigError) as info:
        mission_from_mapping(data, "mission.toml")
    assert info.value.key == key, str(info.value)
    assert words in info.value.reason, info.value.reason


def test_a_mission_says_what_it_requires_of_each_autopilot(tmp_path: Path) -> None:
    path = tmp_path / "m.toml"
    path.write_text(_example_text() + PARAMETERS)
    required = load_mission(path).parameters
    assert required == ParameterRequirements(
        ardupilot=(
            ParameterRule("FS_GCS_ENABLE", equals=5.0),
            ParameterRule("GUID_TIMEOUT", maximum=3.0),
            ParameterRule("WPNAV_ACCEL", minimum=200.0, maximum=500.0),
            ParameterRule("FENCE_ACTION", one_of=(2.0, 4.0)),
        ),
        px4=(
            ParameterRule("COM_OBL_RC_ACT", one_of=(4.0, 5.0)),
            ParameterRule("COM_OF_LOSS_T", equals=0.5),
        ),
        read_timeout_s=3.0,
    )
    assert required.for_autopilot("px4") == required.px4


def test_without_a_table_nothing_is_required() -> None:
    mission = mission_from_mapping(_example(), "mission.toml")
    assert mission.parameters == ParameterRequirements()
    assert mission.signing_install is False


@pytest.mark.parametrize(
    ("table", "key", "words"),
    [
        ({"ardupilot": {"fs_gcs_enable": 1}}, "parameters.ardupilot.fs_gcs_enable", "A-Z 0-9 _"),
        ({"ardupilot": {"A_NAME_OF_17_CHAR": 1}}, "parameters.ardupilot.A_NAME_OF_17_CHAR", ""),
        ({"ardupilot": {"FS_GCS_ENABLE": True}}, "parameters.ardupilot.FS_GCS_ENABLE", "number"),
        ({"ardupilot": {"FS_GCS_ENABLE": "5"}}, "parameters.ardupilot.FS_GCS_ENABLE", "number"),
        (
            {"ardupilot": {"GUID_TIMEOUT": {"maximum": 3}}},
            "parameters.ardupilot.GUID_TIMEOUT.maximum",
            "unknown",
        ),
        ({"ardupilot": {"GUID_TIMEOUT": {}}}, "parameters.ardupilot.GUID_TIMEOUT", "give min"),
        (
            {"ardupilot": {"GUID_TIMEOUT": {"min": 3, "max": 1}}},
            "parameters.ardupilot.GUID_TIMEOUT",
            "exceeds",
        ),
        ({"ardupilot": {"X": {"one_of": []}}}, "parameters.ardupilot.X.one_of", "non-empty"),
        ({"ardupilot": {"X": {"one_of": [1], "min": 0}}}, "parameters.ardupilot.X", "alone"),
        ({"ardupilot": {"X": {"one_of": [1, "a"]}}}, "parameters.ardupilot.X.one_of", "number"),
        ({"arducopter": {"X": 1}}, "parameters.arducopter", "unknown key"),
        ({"px4": []}, "parameters.px4", "table"),
        ({"timeout_s": 0}, "parameters.timeout_s", "> 0"),
        ({"timeout_s": "5"}, "parameters.timeout_s", "number"),
    ],
)
def test_mistakes_name_their_key(table: dict[str, Any], key: str, words: str) -> None:
    data = _example()
    data["parameters"] = table
    _refused(data, key, words)


def test_signing_install_is_a_boolean_beside_the_key() -> None:
    data = _example()
    data["signing"] = {"key_hex": "ab" * 32, "install": True}
    mission = mission_from_mapping(data, "mission.toml")
    assert mission.signing_install is True and mission.signing_key == bytes([0xAB]) * 32
    data["signing"] = {"key_hex": "ab" * 32, "install": "yes"}
    _refused(data, "signing.install", "boolean")
    data["signing"] = {"install": True}
    _refused(data, "signing", "key_hex or key_file")
    data["signing"] = {"key_hex": "ab" * 32, "instal": True}
    _refused(data, "signing.instal", "unknown key")
