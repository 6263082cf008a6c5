"""The flight's records: one cycle's facts give both the log record and the dashboard
snapshot, so the two agree; the figures stay bounded; the summary of a flight that never
flew says so without nan or inf."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from groundstation.control.types import StepRecord
from groundstation.runtime.records import TOPIC_CYCLE, TOPIC_INTERLOCKS, TOPIC_VEHICLES
from groundstation.safety.monitors import Action
from tests.runtime.cycle_rig import Rig, four_vehicles


class MemoryLog:
    """Stands in for the log sink: keeps what the station writes."""

    path = Path("memory.mcap")
    error: str | None = None

    def __init__(self) -> None:
        self.steps: list[StepRecord] = []
        self.events: list[tuple[str, dict[str, Any], float]] = []

    def step(self, record: StepRecord) -> None:
        self.steps.append(record)

    def event(self, topic: str, payload: dict[str, Any], t_s: float) -> None:
        self.events.append((topic, payload, t_s))

    def topic(self, name: str) -> list[dict[str, Any]]:
        return [payload for topic, payload, _ in self.events if topic == name]


def test_the_log_record_and_the_snapshot_of_a_cycle_say_the_same() -> None:
    log = MemoryLog()
    r = Rig.flocking(four_vehicles(), log=log)
    try:
        r.fly(25)
        r.dmpc.failing = {1}  # v2 brakes: no longer in the flock's graph on the dashboard
        r.fly(10)
        record, snap = log.steps[-1], r.records.snapshot()
        assert snap is not None and record.k == r.records.cycles == 35
        assert record.t_s == snap.t_s
        for i, v in enumerate(snap.vehicles):
            assert v.position_enu_m is not None
            np.testing.assert_array_equal(record.position_m[i], v.position_enu_m[:2])
        # The dashboard's graph is the log's (4) among the flocking vehicles.
        flocking = {i for i, v in enumerate(snap.vehicles) if v.status == "flocking"}
        assert flocking == {0, 2, 3}
        assert set(snap.edges) == {(a, b) for a, b in record.edges if {a, b} <= flocking}
        assert any(1 in e for e in record.edges)  # v2 is still measured, and logged
        assert record.stats.iterations == snap.iterations >= 1
        assert record.stats.separation_bound_m == snap.separation_bound_m
        (vehicles,) = log.topic(TOPIC_VEHICLES)[-1:]
        assert [v["status"] for v in vehicles["vehicles"]] == [v.status for v in snap.vehicles]
        assert [v["action"] for v in vehicles["vehicles"]] == [v.action for v in snap.vehicles]
        assert snap.vehicles[1].action == Action.BRAKE.name
        errors = [c["errors"] for c in log.topic(TOPIC_CYCLE)]
        assert errors[24] == {} and errors[25] == {"1": "RuntimeError: injected"}
        assert [p["kind"] for p in log.topic(TOPIC_INTERLOCKS)] == ["controller_failure"]
    finally:
        r.close()


def test_the_snapshot_keeps_only_the_latest_events_and_the_figures_stay_fixed() -> None:
    r = Rig.flocking(four_vehicles())
    try:
        for k in range(70):
            r.cycle.apply(r.supervisor.estop(r.clock() + 0.001 * k, "v1"))
        r.fly(1)
        snap = r.records.snapshot()
        assert snap is not None and len(snap.events) == 50  # RECENT_EVENTS
        assert len(r.supervisor.events()) == 70  # the summary has every one
        before = r.records.figures.latency._counts.nbytes
        r.fly(50)
        assert r.records.figures.latency.count > 50
        assert r.records.figures.latency._counts.nbytes == before
    finally:
        r.close()


def test_a_vehicle_up_that_never_flew_the_flock_is_a_problem_of_the_flight() -> None:
    r = Rig.flocking(four_vehicles())
    try:
        assert r.records.problems(flocked=False) == ()  # no flocking step: nothing owed
        assert r.records.problems(flocked=True) == tuple(
            f"{vid} never flew the flock" for vid in ("v1", "v2", "v3", "v4")
        )
        r.fly(5)
        assert r.records.problems(flocked=True) == ()
        summary = r.records.summary(
            completed=True, reason="", flock_s=0.5, flocked=True, controller_processes=1
        )
        # every vehicle flew the flock; a summary taken with them still up says so
        assert summary.completed and summary.cycles == 5
        assert summary.problems == tuple(
            f"{vid} had not landed and disarmed when the flight ended (armed, in the air)"
            for vid in ("v1", "v2", "v3", "v4")
        )
        assert [v.flock_cycles for v in summary.vehicles] == [5, 5, 5, 5]
    finally:
        r.close()
