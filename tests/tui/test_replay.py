"""Replaying recorded logs: snapshots at a time, the map and table, the timeline keys."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from groundstation.errors import LogFormatError
from groundstation.log.mcap_log import read_flight_log
from groundstation.tui.app import DashboardApp
from groundstation.tui.replay import SPEEDS, ReplaySource, Timeline
from groundstation.tui.widgets import EventLog, FlockMap, SeriesPlot, VehicleTable
from tests.tui.conftest import run_async, screen_text
from tests.tui.logs import write_sim_log, write_station_log

pytestmark = pytest.mark.timeout(120)


class ManualClock:
    def __init__(self) -> None:
        self.now = 50.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """30 steps of the 4-vehicle experiment scenario flown by DMPC."""
    return write_sim_log(tmp_path_factory.mktemp("replay") / "experiment.mcap")


@pytest.fixture(scope="module")
def station_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_station_log(tmp_path_factory.mktemp("replay") / "station.mcap")


def test_snapshots_of_a_simulator_log_match_the_log(sim_log: Path) -> None:
    log = read_flight_log(sim_log)
    source = ReplaySource.from_path(sim_log)
    assert not source.has_station_channels
    assert (source.start_s, source.end_s) == (0.0, pytest.approx(2.9))
    i = 15
    snap = source.snapshot_at(float(log.t_s[i]) + 0.04)  # between two steps: the earlier one
    assert snap.t_s == pytest.approx(log.t_s[i])
    assert [v.vehicle_id for v in snap.vehicles] == ["v0", "v1", "v2", "v3"]
    for k, vehicle in enumerate(snap.vehicles):
        assert vehicle.position_enu_m is not None and vehicle.setpoint_velocity_enu_mps is not None
        np.testing.assert_allclose(vehicle.position_enu_m[:2], log.position_m[i, k])
        planned = log.velocity_mps[i, k] + 0.1 * log.input_mps2[i, k]
        np.testing.assert_allclose(vehicle.setpoint_velocity_enu_mps[:2], planned)
    assert snap.edges == log.edges[i]
    assert snap.iterations == log.iterations[i]
    assert snap.r_sep_m == pytest.approx(0.25)
    pairwise = [
        np.linalg.norm(log.position_m[i, a] - log.position_m[i, b])
        for a in range(4)
        for b in range(a + 1, 4)
    ]
    assert snap.min_separation_m == pytest.approx(min(pairwise))
    np.testing.assert_allclose(snap.obstacles[0].position_m, log.obstacle_position_m[i, 0])
    assert source.snapshot_at(float(log.t_s[i]) + 0.04) is snap  # unchanged: same object


@run_async
async def test_replay_shows_the_map_and_table_at_a_given_time(sim_log: Path) -> None:
    log = read_flight_log(sim_log)
    app = DashboardApp(ReplaySource.from_path(sim_log), start_playing=False)
    async with app.run_test(size=(100, 30)) as pilot:
        await pilot.press("2")  # select v1
        assert app.timeline is not None
        app.timeline.seek_to(2.0)
        await pilot.press("right")  # seek on by 1 s... clamped to the end
        await pilot.pause()
        assert app.timeline.position_s == pytest.approx(2.9)
        await pilot.press("left")
        await pilot.pause()
        i = int(np.argmin(np.abs(log.t_s - 1.9)))
        assert app.current is not None and app.current.t_s == pytest.approx(log.t_s[i])

        row = app.query_one(VehicleTable).row_text("v1")
        speed = float(np.linalg.norm(log.velocity_mps[i, 1]))
        assert (row["sel"], row["status"], row["link"]) == (">", "flocking", "ok")
        assert float(row["speed"]) == pytest.approx(speed, abs=0.006)

        grid = app.query_one(FlockMap).current_grid()
        assert grid is not None
        col, line = grid.cell_of(*log.position_m[i, 1])
        assert grid.lines[line][col - 1 : col + 3] == "[v1]"  # the selected vehicle, where it is
        ox, oy = log.obstacle_position_m[i, 0]
        ocol, orow = grid.cell_of(ox, oy)
        assert grid.lines[orow][ocol] == "+"  # the obstacle's centre ...
        assert "o" in grid.text  # ... and its ring
        assert "REPLAY experiment" in screen_text(app)
        assert "PAUSED" in app.status_text() and "t 1.9/2.9 s" in app.status_text()


@run_async
async def test_timeline_keys_pause_speed_and_seek(sim_log: Path) -> None:
    clock = ManualClock()
    app = DashboardApp(ReplaySource.from_path(sim_log), clock=clock, start_playing=True)
    async with app.run_test(size=(100, 30)) as pilot:
        tl = app.timeline
        assert tl is not None and tl.playing
        await pilot.press("plus")
        assert tl.speed == 2.0
        clock.now += 0.5
        app.refresh_snapshot()
        assert tl.position_s == pytest.approx(1.0)  # 0.5 s of wall time at 2×
        await pilot.press("space")  # pause
        clock.now += 5.0
        app.refresh_snapshot()
        assert not tl.playing and tl.position_s == pytest.approx(1.0)
        await pilot.press("minus", "minus", "minus")
        assert tl.speed == 0.25
        await pilot.press("end")
        assert tl.position_s == pytest.approx(2.9)
        await pilot.press("home")
        assert tl.position_s == 0.0
        await pilot.pause()
        separation = app.query_one("#separation", SeriesPlot)
        assert len(separation.values) == 1 and separation.threshold == pytest.approx(0.25)


@run_async
async def test_a_station_log_replays_telemetry_interlocks_and_operator_notes(
    station_log: Path,
) -> None:
    app = DashboardApp(ReplaySource.from_path(station_log), start_playing=False)
    async with app.run_test(size=(100, 30)) as pilot:
        assert app.timeline is not None
        app.timeline.seek_to(0.55)
        app.refresh_snapshot()
        await pilot.pause()
        table = app.query_one(VehicleTable)
        assert table.row_text("a2")["status"] == "flocking"
        before = app.query_one(EventLog).lines
        assert any("step flock" in line for line in before)  # the mission steps so far
        assert not any("separation" in line or "hold" in line for line in before)

        app.timeline.seek_to(1.5)
        app.refresh_snapshot()
        await pilot.pause()
        row = table.row_text("a2")
        assert (row["status"], row["interlock"], row["mode"]) == ("overridden", "HOLD", "BRAKE")
        assert row["battery"] == "79%" and row["age"] == "0.03" and row["setpoint"] == "-"
        assert table.row_text("a1")["setpoint"] == "1.00"
        lines = app.query_one(EventLog).lines
        assert any("a2 separation: HOLD" in line for line in lines)
        assert any("operator hold a2" in line for line in lines)
        assert app.current is not None
        assert app.current.phase == "flock"
        assert app.current.missed_deadlines == 1  # one step over the 100 ms period
        grid = app.query_one(FlockMap).current_grid()
        assert grid is not None and "a3" in grid.text and "[a1]" in grid.text


def test_timeline_clamps_and_restarts() -> None:
    tl = Timeline(0.0, 10.0)
    for _ in range(10):
        tl.faster()
    assert tl.speed == SPEEDS[-1] == 8.0
    assert tl.advance(2.0) == 10.0 and not tl.playing  # pauses at the end
    tl.toggle()
    assert tl.playing and tl.position_s == 0.0  # playing again from the start
    assert tl.seek(-5.0) == 0.0
    assert tl.seek_to(99.0) == 10.0


def test_a_file_that_is_not_a_log_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    with pytest.raises(LogFormatError, match=r"bad\.mcap"):
        ReplaySource.from_path(bad)
