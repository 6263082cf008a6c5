"""The registry of bridge kinds: what the mission loader and the flight ask of a kind."""

from __future__ import annotations

import copy
import tomllib

import pytest

from bridges.kinds import BRIDGE_KINDS, BridgeKind, BridgeSettings, bridge_kind, register
from groundstation.errors import ConfigError
from groundstation.missions import mission_from_mapping
from groundstation.runtime.compose import make_bridges
from tests.runtime.conftest import ROOT


def test_the_registry_names_each_kind_the_loader_accepts() -> None:
    assert tuple(BRIDGE_KINDS) == ("mavlink", "crazyflie")
    assert bridge_kind("mavlink").sysid_required and bridge_kind("mavlink").geodetic
    assert bridge_kind("crazyflie").address_ok("radio://0/80/2M/E7E7E7E701")
    assert not bridge_kind("crazyflie").address_ok("udpout:127.0.0.1:14550")
    assert bridge_kind("mavlink").address_ok("anything pymavlink takes")
    with pytest.raises(KeyError, match="known: mavlink, crazyflie"):
        bridge_kind("ros")
    with pytest.raises(ValueError, match="already registered"):
        register(BridgeKind("mavlink", "x:y"))


def test_a_new_kind_is_one_registration_and_the_loader_and_the_flight_use_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    built: list[BridgeSettings] = []

    class _Toy:  # stands in for a bridge class: only building is exercised here
        def __init__(self, settings: BridgeSettings) -> None:
            built.append(settings)

    import sys
    import types

    module = types.ModuleType("toy_bridge_for_test")
    module.build = _Toy  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "toy_bridge_for_test", module)
    monkeypatch.setitem(
        BRIDGE_KINDS,
        "toy",
        BridgeKind(
            "toy",
            "toy_bridge_for_test:build",
            address_schemes=("toy://",),
            address_hint="a toy needs a toy:// address",
            response_delay_s={"": 0.05},
            velocity_lead={"": 0.25},
        ),
    )
    data = tomllib.loads((ROOT / "examples" / "sitl-4.toml").read_text())
    data["vehicles"][0]["bridge"] = "toy"
    data["vehicles"][0]["address"] = "udp://wrong"
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.address.*a toy needs a toy://"):
        mission_from_mapping(copy.deepcopy(data), "toy.toml")
    data["vehicles"][0]["address"] = "toy://1"
    mission = mission_from_mapping(copy.deepcopy(data), "toy.toml")
    assert mission.vehicles[0].response_delay_s == 0.05
    from groundstation.missions import velocity_lead

    assert velocity_lead(mission.vehicles[0]) == 0.25
    bridges = make_bridges(mission)
    assert isinstance(bridges["v1"], _Toy) and built[0].address == "toy://1"
    assert type(bridges["v2"]).__name__ == "MavlinkBridge"
