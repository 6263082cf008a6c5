"""A control cycle over a fleet in memory, in simulated time (tests/runtime/test_cycle.py,
test_records.py): the station's parts wired as :class:`~groundstation.runtime.station.Station`
wires them, with a :class:`SimClock`, memory vehicles already flocking in the air, the
synchronous flock controller and commands run inline."""

from __future__ import annotations

import math
import threading
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridges.base import Setpoint
from groundstation.control.guarantee import guarantees
from groundstation.missions import Mission, mission_from_mapping
from groundstation.runtime.cycle import ControlCycle
from groundstation.runtime.fleet import Fleet, Status
from groundstation.runtime.records import FlightRecords
from groundstation.runtime.sequence import MissionSequence, OperatorQueue
from groundstation.safety.monitors import SafetySupervisor
from tests.runtime.memory_fleet import (
    InlineExecutor,
    MemoryVehicle,
    SimClock,
    SyncDmpc,
    memory_fleet,
)

ROOT = Path(__file__).resolve().parents[2]
AIRBORNE_Z = 0.2  # above this a vehicle counts as in the air (m)


def four_vehicles(**reference: Any) -> Mission:
    """examples/sitl-4.toml (four vehicles 2.5 m apart, r_n 1.5 m), its reference
    replaced by ``reference`` if given."""
    data = four_vehicles_data()
    if reference:
        data["reference"] = reference
    return mission_from_mapping(data, "<test>")


def four_vehicles_data(*, flock_s: float | None = None) -> dict[str, Any]:
    """examples/sitl-4.toml as a mapping to edit; ``flock_s``: its flock step's length."""
    data = tomllib.loads((ROOT / "examples" / "sitl-4.toml").read_text())
    if flock_s is not None:
        for step in data["sequence"]:
            if step["action"] == "flock":
                step["duration_s"] = flock_s
    return data


@dataclass
class Rig:
    """A control cycle over a memory fleet that is already in the air, flocking."""

    mission: Mission
    clock: SimClock
    vehicles: dict[str, MemoryVehicle]
    fleet: Fleet
    supervisor: SafetySupervisor
    records: FlightRecords
    operator: OperatorQueue
    cycle: ControlCycle
    dmpc: SyncDmpc
    sequence: MissionSequence
    lines: list[str] = field(default_factory=list)
    min_separation_m: float = math.inf  # truth: closest two airborne vehicles came

    @classmethod
    def flocking(cls, mission: Mission, log: Any = None) -> Rig:
        """In the air at the takeoff altitude, flocking (as the takeoff step leaves them)."""
        rig = cls.on_ground(mission, log, airborne_m=mission.takeoff_altitude_m)
        for v in rig.fleet:
            v.status, v.took_off = Status.FLOCKING, True
        rig.cycle.begin_flocking()
        return rig

    @classmethod
    def on_ground(
        cls,
        mission: Mission,
        log: Any = None,
        *,
        airborne_m: float | None = None,
        interactive: bool = False,
    ) -> Rig:
        """On the ground at their starts, idle: for the mission sequence to fly
        (``interactive``: waiting for the operator's ``proceed`` before every step)."""
        clock = SimClock()
        vehicles = memory_fleet(mission, clock, airborne_m=airborne_m)
        fleet = Fleet(mission, vehicles, executor=lambda _vid: InlineExecutor())
        supervisor = SafetySupervisor(mission.interlocks, mission.fence, fleet.ids)
        lines: list[str] = []
        records = FlightRecords(
            mission,
            fleet,
            supervisor,
            guarantees(mission.flock, mission.admm),
            log=log,
            clock=clock,
            progress=lines.append,
        )
        operator = OperatorQueue()
        cycle = ControlCycle(
            mission,
            fleet,
            supervisor,
            records,
            clock=clock,
            stop=threading.Event(),
            wait=clock.advance,
            sleep=clock.advance,
            before_cycle=operator.drain,
        )
        dmpc = SyncDmpc(mission.flock, mission.admm)
        cycle.controller = dmpc
        sequence = MissionSequence(
            mission,
            fleet,
            supervisor,
            records,
            cycle,
            operator,
            clock=clock,
            stop=cycle.stop,
            wait=clock.advance,
            interactive=interactive,
        )
        return cls(
            mission,
            clock,
            vehicles,
            fleet,
            supervisor,
            records,
            operator,
            cycle,
            dmpc,
            sequence,
            lines,
        )

    def record_setpoints(self) -> list[Setpoint]:
        """Every setpoint the station hands any vehicle from now on, in order."""
        sent: list[Setpoint] = []
        for bridge in self.vehicles.values():
            original = bridge.send_setpoint

            def record(setpoint: Setpoint, original: Any = original) -> None:
                sent.append(setpoint)
                original(setpoint)

            bridge.send_setpoint = record  # type: ignore[method-assign]
        return sent

    def measure_truth(self) -> None:
        """Keep :attr:`min_separation_m` over every physics step from now on (for a
        mission flown by :attr:`sequence`, whose cycles the rig does not step)."""
        self.clock.watch(lambda _now: self._measure() or False)

    def after_flocking(self, delay_s: float, fault: Callable[[], object]) -> None:
        """Call ``fault()`` ``delay_s`` into the flocking step (on the station thread,
        between two physics steps)."""

        def due(now: float) -> bool:
            start = self.cycle.flock_start_s
            if start is None or now < start + delay_s:
                return False
            fault()
            return True

        self.clock.watch(due)

    @property
    def period_s(self) -> float:
        return self.mission.flock.sample_time_s

    def fly(self, cycles: int, *, control: bool = True) -> None:
        """Step ``cycles`` cycles by hand, each followed by a period of simulated time."""
        for _ in range(cycles):
            now = self.clock()
            self.cycle.step(now, now + self.period_s, control=control)
            self.clock.advance(self.period_s)
            self._measure()

    def _measure(self) -> None:
        up = [
            v.position_enu_m[:2] for v in self.vehicles.values() if v.position_enu_m[2] > AIRBORNE_Z
        ]
        for i in range(len(up)):
            for j in range(i):
                self.min_separation_m = min(
                    self.min_separation_m, float(np.linalg.norm(up[i] - up[j]))
                )

    def centroid_m(self, ids: list[str] | None = None) -> np.ndarray:
        chosen = [self.vehicles[i] for i in ids or list(self.vehicles)]
        return np.mean([v.position_enu_m[:2] for v in chosen], axis=0)

    def speed_mps(self, vid: str) -> float:
        return float(np.linalg.norm(self.vehicles[vid].velocity_enu_mps[:2]))

    def kinds(self, vid: str) -> set[str]:
        return {e.kind for e in self.supervisor.events() if e.vehicle_id == vid}

    def close(self) -> None:
        self.fleet.close()
