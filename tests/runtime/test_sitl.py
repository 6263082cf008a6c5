"""Which simulator stands in for a mission: by its vehicles' bridge kind."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from bridges.kinds import BRIDGE_KINDS
from groundstation.errors import ConfigError
from groundstation.missions import mission_from_mapping
from groundstation.runtime.sitl import SIMULATORS, start_simulation

ROOT = Path(__file__).resolve().parents[2]


def test_every_simulator_stands_in_for_a_registered_bridge_kind() -> None:
    assert set(SIMULATORS) <= set(BRIDGE_KINDS)
    assert {"mavlink", "crazyflie"} <= set(SIMULATORS)


def test_a_mission_of_two_kinds_is_refused_naming_both() -> None:
    data = tomllib.loads((ROOT / "examples" / "sitl-4.toml").read_text())
    cf = data["vehicles"][-1]
    cf.update(bridge="crazyflie", address="udp://127.0.0.1:19950")
    for key in ("sysid", "autopilot"):
        cf.pop(key, None)
    mission = mission_from_mapping(data, "mixed.toml")
    with pytest.raises(ConfigError, match="crazyflie and mavlink") as err:
        start_simulation(mission)
    assert err.value.key == "vehicles"
