"""80×24 and a large terminal: both render, without colour, and show the essentials."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation.tui.app import DashboardApp
from groundstation.tui.live import LiveSource
from groundstation.tui.replay import ReplaySource
from groundstation.tui.widgets import EventLog, FlockMap, SeriesPlot, StatsPanel, VehicleTable
from tests.tui.conftest import run_async, screen_text, settled
from tests.tui.fakes import FakeStation
from tests.tui.logs import write_station_log

pytestmark = pytest.mark.timeout(60)

SMALL = (80, 24)
LARGE = (160, 50)


@pytest.mark.parametrize("size", [SMALL, LARGE], ids=["80x24", "160x50"])
@run_async
async def test_live_dashboard_with_ten_vehicles_fits(size: tuple[int, int]) -> None:
    fake = FakeStation(10)
    app = DashboardApp(LiveSource(fake))
    async with app.run_test(size=size) as pilot:
        await pilot.press("n", "n", "n", "n")
        await settled(pilot, app)
        fake.settle()
        await pilot.press("n")
        await settled(pilot, app)
        for _ in range(5):
            fake.tick()
        app.refresh_snapshot()
        await pilot.pause()
        text = screen_text(app)
        lines = text.splitlines()
        assert len(lines) == size[1] and all(len(line) <= size[0] for line in lines)

        # Every widget lies on the screen; the map and the table are never squeezed out.
        screen = app.screen.region
        for widget in (FlockMap, VehicleTable, StatsPanel, EventLog):
            region = app.query_one(widget).region
            assert region.area > 0 and screen.contains_region(region), widget.__name__
        assert app.query_one(FlockMap).size.height >= 8

        # The essentials, as text (no colour needed).
        assert "LIVE fake" in lines[0] and "next: land (n)" in lines[0]
        assert "ADMM it" in text and "min sep" in text and "track e" in text
        assert "events (" in text
        for vid in ("v1", "v5", "v10"):
            assert any(line.lstrip(" >").startswith(vid + " ") for line in lines), vid
        grid = app.query_one(FlockMap).current_grid()
        assert grid is not None and "[v1]" in grid.text and "v10" in grid.text
        footer = lines[-1]
        for key in ("n Next", "h Hold", "l/L Land", "e E-stop", "k/K Kill", "q Quit"):
            assert key in footer, key

        plots = app.query(SeriesPlot)
        if size == SMALL:
            assert all(not plot.display or plot.region.area == 0 for plot in plots)
        else:
            assert all(plot.region.height >= 5 for plot in plots)
            assert "min sep [m]" in text and "track err e(k)" in text
            sep = app.query_one("#separation", SeriesPlot).plot_lines()
            assert any("-" * 10 in line for line in sep)  # the r_n line


@pytest.mark.parametrize("size", [SMALL, LARGE], ids=["80x24", "160x50"])
@run_async
async def test_replay_fits(size: tuple[int, int], tmp_path: Path) -> None:
    source = ReplaySource.from_path(write_station_log(tmp_path / "station.mcap"))
    app = DashboardApp(source, start_playing=False)
    async with app.run_test(size=size) as pilot:
        await pilot.press("end")
        await pilot.pause()
        text = screen_text(app)
        assert "REPLAY station-test" in text and "PAUSED" in text
        assert "a2" in text and "overridden" in text and "HOLD" in text
        footer = text.splitlines()[-1]
        assert "Play/pause" in footer and "seek" in footer and "Kill" not in footer


@run_async
async def test_resizing_from_large_to_small_hides_the_plots() -> None:
    fake = FakeStation(4)
    app = DashboardApp(LiveSource(fake))
    async with app.run_test(size=LARGE) as pilot:
        await pilot.pause()
        assert all(plot.region.area > 0 for plot in app.query(SeriesPlot))
        await pilot.resize_terminal(*SMALL)
        await pilot.pause()
        assert all(plot.region.area == 0 for plot in app.query(SeriesPlot))
        assert app.query_one(FlockMap).region.area > 0
