"""One flight of the real station against simulated MAVLink vehicles, flown from the
dashboard's keys: step through the mission, hold one vehicle, land them all."""

from __future__ import annotations

import threading

import pytest

from groundstation.runtime.compose import make_bridges
from groundstation.runtime.station import FlightSummary, Station
from groundstation.tui.app import DashboardApp
from groundstation.tui.launch import missing_operator_methods
from groundstation.tui.live import LiveSource
from groundstation.tui.widgets import FlockMap, VehicleTable
from tests.runtime.conftest import make_mission, mission_data, sitl
from tests.tui.conftest import run_async, screen_text, until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

if missing_operator_methods(Station):  # pragma: no cover - the station has them now
    pytest.skip(
        f"Station lacks {missing_operator_methods(Station)} of OperatorControls",
        allow_module_level=True,
    )


@run_async
async def test_the_dashboard_flies_the_station_through_its_operator_controls() -> None:
    mission = make_mission(mission_data())
    ids = [v.vehicle_id for v in mission.vehicles]
    with sitl(mission):
        station = Station(mission, make_bridges(mission), interactive=True)
        out: list[FlightSummary] = []
        flight = threading.Thread(target=lambda: out.append(station.fly()), daemon=True)
        flight.start()
        source = LiveSource(
            station,
            sequence=tuple(step.action for step in mission.sequence),
            max_speed_mps=mission.flock.max_speed_mps,
        )
        app = DashboardApp(source)
        try:
            async with app.run_test(size=(80, 24)) as pilot:

                def phase() -> str:
                    return app.current.phase if app.current is not None else ""

                def rows() -> dict[str, dict[str, str]]:
                    table = app.query_one(VehicleTable)
                    return {vid: table.row_text(vid) for vid in ids}

                await until(pilot, lambda: phase() == "ready: connect", timeout_s=15)
                assert "next: connect (n)" in app.status_text()
                for step in ("prearm", "arm", "takeoff", "flock"):
                    await pilot.press("n")
                    ready = f"ready: {step}"
                    await until(pilot, lambda: phase() == ready, timeout_s=60)  # noqa: B023
                assert {r["armed"] for r in rows().values()} == {"yes"}
                await until(pilot, lambda: {r["status"] for r in rows().values()} == {"flocking"})
                await pilot.press("n")  # start flocking
                await until(pilot, lambda: phase() == "flock", timeout_s=10)
                grid = app.query_one(FlockMap).current_grid()
                assert grid is not None and all(vid in grid.text for vid in ids)
                assert "ADMM it" in screen_text(app)

                await pilot.press("2", "h")
                await until(pilot, lambda: rows()[ids[1]]["status"] == "overridden", timeout_s=10)
                assert rows()[ids[0]]["status"] == "flocking"

                await pilot.press("L")
                await until(
                    pilot,
                    lambda: all(r["status"] == "landed" for r in rows().values()),
                    timeout_s=60,
                )
                assert {r["armed"] for r in rows().values()} == {"no"}
                log = "\n".join(app.log_lines)
                assert f"ok hold {ids[1]}" in log and "ok land all" in log
        finally:
            station.stop_requested.set()
            flight.join(timeout=60)
    assert out and all(v.landed for v in out[0].vehicles)
