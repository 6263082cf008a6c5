"""The dashboard flying the fake station: keys → OperatorControls → vehicles → screen."""

from __future__ import annotations

import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import pytest
from textual.pilot import Pilot
from textual.widgets._footer import FooterKey

from groundstation.tui.app import DashboardApp
from groundstation.tui.live import LiveSource, OperatorCommand, next_step
from groundstation.tui.widgets import EventLog, FlockMap, VehicleTable
from tests.tui.conftest import run_async, settled, until
from tests.tui.fakes import FakeStation

pytestmark = pytest.mark.timeout(60)


class ManualClock:
    """A clock the test moves by hand (the kill window runs on it)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@asynccontextmanager
async def dashboard(
    fake: FakeStation, clock: ManualClock | None = None, *, kill_window_s: float = 3.0
) -> AsyncIterator[tuple[DashboardApp, Pilot[None]]]:
    app = DashboardApp(
        LiveSource(fake, kill_window_s=kill_window_s),
        clock=time.monotonic if clock is None else clock,
    )
    async with app.run_test(size=(100, 30)) as pilot:
        await pilot.pause()
        yield app, pilot


async def fly_to_flock(app: DashboardApp, pilot: Pilot[None], fake: FakeStation) -> None:
    """connect, prearm, arm, take off (and climb), start flocking: five presses of n."""
    await pilot.press("n", "n", "n", "n")
    await settled(pilot, app)
    fake.settle()
    await pilot.press("n")
    await settled(pilot, app)
    fake.tick()
    app.refresh_snapshot()
    await pilot.pause()


def table(app: DashboardApp, vid: str) -> dict[str, str]:
    return app.query_one(VehicleTable).row_text(vid)


def log_text(app: DashboardApp) -> str:
    return "\n".join(app.query_one(EventLog).lines)


@run_async
async def test_mission_keys_take_off_hold_and_land_through_the_controls() -> None:
    fake = FakeStation(4)
    async with dashboard(fake) as (app, pilot):
        assert "next: connect (n)" in app.status_text()
        await pilot.press("n", "n", "n")
        await settled(pilot, app)
        assert fake.calls == [("proceed",)] * 3
        assert table(app, "v1")["armed"] == "yes"
        assert table(app, "v1")["mode"] == "GUIDED"
        assert "next: takeoff (n)" in app.status_text()

        await pilot.press("n")  # take off
        await settled(pilot, app)
        assert {table(app, v.vid)["status"] for v in fake.vehicles} == {"taking-off"}
        fake.settle()
        await pilot.press("n")  # start flocking
        await settled(pilot, app)
        assert all(v.position[2] == pytest.approx(2.0) for v in fake.vehicles)
        assert {table(app, v.vid)["status"] for v in fake.vehicles} == {"flocking"}
        assert fake.phase == "flock"

        # Hold the second vehicle: select it with its number key.
        await pilot.press("2", "h")
        await settled(pilot, app)
        assert fake.calls[-1] == ("hold", "v2")
        assert fake.vehicle("v2").status == "overridden"
        row = table(app, "v2")
        assert (row["sel"], row["status"], row["mode"]) == (">", "overridden", "BRAKE")
        assert "ok hold v2" in log_text(app)
        grid = app.query_one(FlockMap).current_grid()
        assert grid is not None and "[v2]" in grid.text  # the selected vehicle on the map
        for vid in ("v1", "v3", "v4"):
            assert vid in grid.text

        # Land one (tab moves the selection to v3), then all.
        await pilot.press("tab", "l")
        await settled(pilot, app)
        assert fake.calls[-1] == ("land", "v3")
        fake.settle()
        app.refresh_snapshot()
        await pilot.pause()
        assert table(app, "v3")["status"] == "landed"
        assert table(app, "v3")["armed"] == "no"
        assert table(app, "v1")["status"] == "flocking"

        await pilot.press("L")
        await settled(pilot, app)
        assert fake.calls[-1] == ("land", None)
        fake.settle()
        app.refresh_snapshot()
        await pilot.pause()
        assert {table(app, v.vid)["status"] for v in fake.vehicles} == {"landed"}


@run_async
async def test_emergency_stop_lands_everything_and_shows_the_interlock() -> None:
    fake = FakeStation(3)
    async with dashboard(fake) as (app, pilot):
        await fly_to_flock(app, pilot, fake)
        await pilot.press("e")
        await settled(pilot, app)
        assert fake.calls[-1] == ("request_estop", None)
        assert {v.status for v in fake.vehicles} == {"landing"}
        assert {table(app, v.vid)["interlock"] for v in fake.vehicles} == {"LAND"}
        assert "all estop: LAND" in log_text(app)


@run_async
async def test_kill_needs_the_second_press_within_the_window() -> None:
    fake = FakeStation(3)
    clock = ManualClock()
    async with dashboard(fake, clock, kill_window_s=3.0) as (app, pilot):
        await fly_to_flock(app, pilot, fake)
        await pilot.press("1", "k")
        await settled(pilot, app)
        kill = app.pending_kill
        assert kill is not None and kill.vehicle_id == "v1" and kill.token is not None
        assert fake.calls[-1] == ("request_kill", "v1")
        assert fake.vehicle("v1").status == "flocking"  # nothing happened yet
        assert "KILL v1? press k again" in app.status_text()
        assert f"token {kill.token}" in log_text(app)

        clock.now += 1.0
        await pilot.press("k")
        await settled(pilot, app)
        assert fake.calls[-1] == ("confirm_kill", kill.token)
        assert app.pending_kill is None
        assert fake.vehicle("v1").status == "killed"
        assert fake.vehicle("v2").status == "flocking"
        assert table(app, "v1")["interlock"] == "KILL"
        assert table(app, "v1")["status"] == "killed"


@run_async
async def test_kill_without_confirmation_does_nothing() -> None:
    fake = FakeStation(3)
    clock = ManualClock()
    async with dashboard(fake, clock, kill_window_s=3.0) as (app, pilot):
        await fly_to_flock(app, pilot, fake)
        # Too late: the window passes, the next press is a new request.
        await pilot.press("k")
        await settled(pilot, app)
        first = app.pending_kill
        assert first is not None and first.token is not None
        clock.now += 3.5
        app.refresh_snapshot()
        await pilot.pause()
        assert app.pending_kill is None
        assert "not confirmed in time: nothing done" in log_text(app)
        await pilot.press("k")
        await settled(pilot, app)
        second = app.pending_kill
        assert second is not None and second.token not in (None, first.token)

        # Cancelled with escape.
        await pilot.press("escape")
        await pilot.pause()
        assert app.pending_kill is None
        assert "cancelled: nothing done" in log_text(app)

        # K (all) after k (one) is a different kill: a new request, not a confirmation.
        await pilot.press("k", "K")
        await settled(pilot, app)
        assert app.pending_kill is not None and app.pending_kill.vehicle_id is None

        names = [call[0] for call in fake.calls]
        assert names.count("request_kill") == 4
        assert "confirm_kill" not in names
        assert {v.status for v in fake.vehicles} == {"flocking"}


@run_async
async def test_a_rejected_kill_is_reported_not_swallowed() -> None:
    fake = FakeStation(2, kill_confirm_s=1.0)
    clock = ManualClock()
    fake._clock = clock  # the station's own window runs on the same clock
    async with dashboard(fake, clock, kill_window_s=3.0) as (app, pilot):
        await fly_to_flock(app, pilot, fake)
        await pilot.press("k")
        await settled(pilot, app)
        clock.now += 2.0  # inside the dashboard's window, past the station's
        await pilot.press("k")
        await settled(pilot, app)
        assert fake.calls[-1][0] == "confirm_kill"
        assert "failed: KillRejected" in log_text(app)
        assert any("KillRejected" in str(n.message) for n in app._notifications)
        assert fake.vehicle("v1").status == "flocking"


@run_async
async def test_arrow_keys_change_the_reference_velocity_and_p_pauses() -> None:
    fake = FakeStation(2)
    async with dashboard(fake) as (app, pilot):
        await fly_to_flock(app, pilot, fake)
        await pilot.press("right", "right", "up")
        await settled(pilot, app)
        refs = [call[1] for call in fake.calls if call[0] == "set_reference_velocity"]
        assert refs == [(0.6, 0.0), (0.7, 0.0), (0.7, 0.1)]
        assert tuple(fake.reference_velocity) == pytest.approx((0.7, 0.1))
        assert "ref (+0.7,+0.1)" in app.status_text()

        await pilot.press("p")
        await settled(pilot, app)
        assert fake.calls[-1] == ("pause",)
        assert app.paused and "paused" in app.status_text()
        await pilot.press("p")
        await settled(pilot, app)
        assert fake.calls[-1] == ("resume",)
        assert not app.paused


@run_async
async def test_the_ui_stays_responsive_while_a_command_blocks() -> None:
    fake = FakeStation(3, call_delay_s=0.5)
    async with dashboard(fake) as (app, pilot):
        await pilot.press("h", "tab")
        await until(pilot, lambda: app.selected == 1)
        # The selection moved while the hold was still blocking in the command thread.
        assert app.commands_in_flight == 1
        assert "> hold v1 ..." in log_text(app)
        await settled(pilot, app)
        assert "ok hold v1" in log_text(app)
        assert fake.calls == [("hold", "v1")]


@run_async
async def test_footer_lists_the_operator_keys() -> None:
    fake = FakeStation(2)
    async with dashboard(fake) as (app, pilot):
        await until(pilot, lambda: bool(app.query(FooterKey)))
        shown = {key.description for key in app.query(FooterKey)}
        assert {"Next", "Pause", "Hold", "Land", "E-stop", "Kill", "Quit"} <= shown
        assert "Play/pause" not in shown


def test_next_step_follows_the_station_phase() -> None:
    seq = ("connect", "prearm", "arm", "takeoff", "flock", "land")
    assert next_step(seq, "ready: arm", 0) == "arm"
    assert next_step(seq, "connect", 1) == "prearm"
    assert next_step(seq, None, 2) == "arm"
    assert next_step(seq, "land", 5) is None


def test_commands_check_their_arguments() -> None:
    with pytest.raises(ValueError, match="unknown"):
        OperatorCommand("takeoff")
    with pytest.raises(ValueError, match="token"):
        OperatorCommand("confirm_kill")
    assert OperatorCommand("land").describe() == "land all"
