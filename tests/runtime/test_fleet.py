"""The fleet book: a vehicle's blocking commands run on its own command thread, and
what they came to comes back to the station thread as an event, never as a write to the
book from the command thread."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np
import pytest

from groundstation.missions import resolve_mission
from groundstation.runtime.fleet import CommandDone, Fleet, Status
from tests.runtime.memory_fleet import MemoryVehicle, SimClock, memory_fleet


@pytest.fixture
def fleet() -> Iterator[tuple[Fleet, dict[str, MemoryVehicle]]]:
    mission = resolve_mission("sitl-4")
    vehicles = memory_fleet(mission, SimClock(), airborne_m=2.0)
    book = Fleet(mission, vehicles)  # real command threads
    yield book, vehicles
    book.close()


def test_a_land_command_comes_back_as_an_event_and_leaves_the_book_alone(
    fleet: tuple[Fleet, dict[str, MemoryVehicle]],
) -> None:
    book, vehicles = fleet
    v = book.vehicle("v2")
    v.status = Status.LANDING
    ran_on: list[str] = []

    def land(timeout_s: float) -> None:
        ran_on.append(threading.current_thread().name)
        vehicles["v2"].land(timeout_s)

    book.submit(v, "land", land, 1.0)
    events = book.events(timeout_s=5.0)
    assert events == [CommandDone("v2", "land")] and events[0].ok
    assert ran_on and ran_on[0].startswith("cmd-v2")  # its own thread, not the caller's
    assert vehicles["v2"].commands == ["land"]
    # The book is the station thread's: the command thread changed nothing of it.
    assert not v.land_sent and not v.land_pending and v.status == Status.LANDING
    assert book.events() == []  # drained


def test_a_failing_command_is_reported_with_its_reason(
    fleet: tuple[Fleet, dict[str, MemoryVehicle]],
) -> None:
    book, vehicles = fleet
    vehicles["v1"].fail_commands["land"] = "no COMMAND_ACK after 3 tries"
    book.submit(book.vehicle("v1"), "land", vehicles["v1"].land, 1.0)
    (done,) = book.events(timeout_s=5.0)
    assert done.vehicle_id == "v1" and done.name == "land" and not done.ok
    assert done.expected and done.error is not None
    assert "no COMMAND_ACK after 3 tries" in done.error


def test_a_bug_in_a_bridge_comes_back_as_an_unexpected_failure_not_swallowed(
    fleet: tuple[Fleet, dict[str, MemoryVehicle]],
) -> None:
    book, _ = fleet

    def broken(timeout_s: float) -> None:
        raise ZeroDivisionError("a bridge bug")

    book.submit(book.vehicle("v3"), "hold", broken, 1.0)
    (done,) = book.events(timeout_s=5.0)
    assert not done.ok and not done.expected
    assert done.error == "ZeroDivisionError: a bridge bug"


def test_commands_of_different_vehicles_run_side_by_side_and_each_reports(
    fleet: tuple[Fleet, dict[str, MemoryVehicle]],
) -> None:
    book, _ = fleet
    release = threading.Event()

    def slow(timeout_s: float) -> None:
        assert release.wait(timeout_s), "never released"

    book.submit(book.vehicle("v1"), "kill", slow, 5.0)  # v1's thread is busy ...
    book.submit(book.vehicle("v4"), "kill", lambda _t: None, 5.0)  # ... v4's is not
    assert book.events(timeout_s=5.0) == [CommandDone("v4", "kill")]
    release.set()
    assert book.events(timeout_s=5.0) == [CommandDone("v1", "kill")]


def test_the_book_knows_each_vehicle_by_id_and_index() -> None:
    mission = resolve_mission("sitl-4")
    book = Fleet(mission, memory_fleet(mission, SimClock()))
    try:
        assert book.ids == ("v1", "v2", "v3", "v4")
        assert [v.index for v in book] == [0, 1, 2, 3] and book[2].vid == "v3"
        assert book.get("v9") is None
        with pytest.raises(ValueError, match="no vehicle 'v9'"):
            book.vehicle("v9")
        tel = book[0].bridge.telemetry()
        assert book[0].home_z_of(tel) == 0.0  # no home reported, no ground seen: 0
        book[0].ground_z = 0.4
        assert book[0].home_z_of(tel) == 0.4
        np.testing.assert_allclose(book[0].last_input, [0.0, 0.0])
    finally:
        book.close()


def test_a_book_needs_a_bridge_for_every_vehicle() -> None:
    mission = resolve_mission("sitl-4")
    bridges = memory_fleet(mission, SimClock())
    del bridges["v3"]
    with pytest.raises(ValueError, match="no bridge for v3"):
        Fleet(mission, bridges)
