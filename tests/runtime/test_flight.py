"""The composition root of a flight: what it starts, it closes, in every outcome."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation.log.mcap_log import read_run_metadata
from groundstation.runtime.flight import assemble_flight
from groundstation.runtime.sitl import SitlError, SitlProcess
from tests.runtime.conftest import make_mission, mission_data


def test_a_flight_assembled_with_its_simulators_runs_its_mission_and_closes_them(
    tmp_path: Path,
) -> None:
    data = mission_data("sitl-4.toml")
    # Connected and checked over their UDP links is what the assembly is for; taking off,
    # flocking and landing are flown by tests/runtime/test_sitl_flights.py.
    data["sequence"] = [{"action": "connect"}, {"action": "prearm"}]
    mission = make_mission(data)
    lines: list[str] = []
    said: list[str] = []
    log = tmp_path / "flight.mcap"
    with assemble_flight(
        mission, sitl="sim", log_path=log, announce=said.append, progress=lines.append
    ) as flight:
        assert isinstance(flight.sim, SitlProcess) and flight.poses is None
        assert set(flight.bridges) == {v.vehicle_id for v in mission.vehicles}
        summary = flight.fly()
    assert summary.completed, (summary.reason, lines[-5:])
    assert said == ["starting 4 simulated vehicles"]
    with pytest.raises(SitlError, match="exited"):  # closed on leaving
        flight.sim.command("state")
    meta = read_run_metadata(log)  # closed, and readable
    assert meta["kind"] == "flight" and meta["scenario"] == mission.settings.name


def test_what_was_started_is_closed_when_the_assembly_is_left_by_an_error(
    tmp_path: Path,
) -> None:
    mission = make_mission(mission_data("sitl-4.toml", flock_s=2.0))
    started = []
    with (
        pytest.raises(RuntimeError, match="the operator's mistake"),
        assemble_flight(mission, sitl="sim", log_path=tmp_path / "f.mcap") as flight,
    ):
        started.append(flight.sim)
        raise RuntimeError("the operator's mistake")
    (sim,) = started
    assert sim is not None
    with pytest.raises(SitlError, match="exited"):
        sim.command("state")
    assert read_run_metadata(tmp_path / "f.mcap")["kind"] == "flight"


def test_a_running_simulator_is_used_and_left_open_and_not_both() -> None:
    mission = make_mission(mission_data("sitl-4.toml", flock_s=2.0))
    with SitlProcess(mission, extra_args=["--ready-after", "1.0"]) as proc:
        with assemble_flight(mission, sim=proc) as flight:
            assert flight.sim is proc
        assert proc.state()["vehicles"]  # still running: the caller's to close
        with (
            pytest.raises(ValueError, match="not both"),
            assemble_flight(mission, sitl="sim", sim=proc),
        ):
            pass
