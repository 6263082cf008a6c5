"""Missions against simulated MAVLink vehicles in a child process (127.0.0.1 only)."""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Collection, Iterator, Sequence
from contextlib import closing, contextmanager
from pathlib import Path
from typing import Any

import pytest

from groundstation.control.admm import LocalController
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.missions import Mission, mission_from_mapping
from groundstation.runtime.flight import assemble_flight
from groundstation.runtime.sitl import SitlProcess, free_udp_ports
from groundstation.runtime.station import FlightSummary, Station
from groundstation.runtime.workers import ControllerFactory, default_controllers

ROOT = Path(__file__).resolve().parents[2]


def free_ports(count: int) -> int:
    """A base port such that base..base+count-1 are free UDP ports on 127.0.0.1."""
    return free_udp_ports(count)


def mission_data(name: str = "sitl-4.toml", *, flock_s: float = 10.0) -> dict[str, Any]:
    """An example mission on free ports, with a shorter flock and a faster reference."""
    data = tomllib.loads((ROOT / "examples" / name).read_text())
    base = free_ports(len(data["vehicles"]))
    for i, v in enumerate(data["vehicles"]):
        v["address"] = f"udpout:127.0.0.1:{base + i}"
    for step in data["sequence"]:
        if step["action"] == "flock":
            step["duration_s"] = flock_s
    data["mission"]["name"] = "test-" + data["mission"]["name"]
    return data


def controllers_as(
    cls: type[LocalController], vehicles: Collection[int] | None = None
) -> ControllerFactory:
    """A controller factory whose controllers of ``vehicles`` (indices; all if None) are
    ``cls`` instances: a faulty controller injected into the real ones."""

    def controllers(flock: FlockParams, admm: AdmmParams, n: int) -> Sequence[LocalController]:
        ctrls = list(default_controllers(flock, admm, n))
        for i in range(n) if vehicles is None else vehicles:
            ctrls[i].__class__ = cls
        return ctrls

    return controllers


def make_mission(data: dict[str, Any]) -> Mission:
    return mission_from_mapping(copy.deepcopy(data), "<test>")


@contextmanager
def sitl(mission: Mission, *extra: str, configure: bool = True) -> Iterator[SitlProcess]:
    """The mission's simulated vehicles; ``configure=False``: with the autopilots' default
    parameters instead of what the mission requires."""
    args = ["--ready-after", "1.0", *extra]
    with closing(SitlProcess(mission, extra_args=args, configure=configure)) as proc:
        yield proc


def fly(
    mission: Mission, log_path: Path | None = None, **station_kwargs: Any
) -> tuple[Station, FlightSummary]:
    """Fly ``mission`` (its vehicles already running) as ``groundstation run`` does."""
    with assemble_flight(mission, log_path=log_path, **station_kwargs) as flight:
        summary = flight.fly()
    return flight.station, summary


@pytest.fixture
def lines() -> list[str]:
    return []
