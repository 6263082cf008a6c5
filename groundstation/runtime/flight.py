"""A flight, assembled in one place: what stands in for the vehicles (if asked), the log,
the bridges, the pose source and the station, started in that order and closed in the
reverse one.

The command line (``groundstation run``), the dashboard (``groundstation tui``), the
flight tests and the flight benchmarks all fly through :func:`assemble_flight`, so a
change to how a flight is put together is made once::

    with assemble_flight(resolve_mission("sitl-4"), sitl="sim", log_path=path) as flight:
        summary = flight.fly()
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridges.base import VehicleBridge
from groundstation.log.mcap_log import run_metadata
from groundstation.missions import Mission
from groundstation.runtime.autopilot_sitl import AutopilotSitlProcess, sitl_mission, start_sitl
from groundstation.runtime.compose import make_bridges, make_pose_source
from groundstation.runtime.logsink import LogSink
from groundstation.runtime.sitl import SimProcess, start_obstacle_with_flock
from groundstation.runtime.station import FlightSummary, Station

if TYPE_CHECKING:
    from bridges.mocap.source import MocapSource

__all__ = ["Flight", "assemble_flight", "flight_log"]


@dataclass(frozen=True, slots=True)
class Flight:
    """The parts of one assembled flight (owned by :func:`assemble_flight`'s ``with``).

    Attributes:
        mission: The mission flown: the one given, or, on real SITL, with the addresses
            where its instances listen (:func:`~groundstation.runtime.autopilot_sitl.
            sitl_mission`).
        station: The station, not yet flying.
        bridges: The vehicles' bridges, by vehicle id.
        sim: What stands in for the vehicles, or None for real ones.
        log: The log sink, or None.
        poses: The mocap pose source, or None (poses from the vehicles' telemetry).
    """

    mission: Mission
    station: Station
    bridges: Mapping[str, VehicleBridge]
    sim: SimProcess | None
    log: LogSink | None
    poses: MocapSource | None

    def fly(self) -> FlightSummary:
        """Fly the mission (:meth:`Station.fly`): blocks until it ends."""
        return self.station.fly()


def flight_log(path: Path, mission: Mission, extra: Mapping[str, str] | None = None) -> LogSink:
    """The log sink of a flight of ``mission`` at ``path``, with its run metadata."""
    return LogSink(
        path,
        run_metadata(
            scenario=mission.settings.name,
            controller="dmpc",
            flock=mission.flock,
            n=len(mission.vehicles),
            admm=mission.admm,
            extra={"kind": "flight", "mission_source": mission.source, **(extra or {})},
        ),
    )


@contextmanager
def assemble_flight(
    mission: Mission,
    *,
    sitl: str | None = None,
    sitl_args: Sequence[str] = (),
    sim: SimProcess | None = None,
    log_path: Path | None = None,
    log_extra: Mapping[str, str] | None = None,
    announce: Callable[[str], None] | None = None,
    **station_kwargs: Any,
) -> Iterator[Flight]:
    """Assemble a flight of ``mission``; everything started is closed on leaving.

    Args:
        mission: What to fly.
        sitl: Start what stands in for the vehicles: ``"sim"`` the project's simulators,
            ``"ardupilot"`` or ``"px4"`` real SITL instances
            (:func:`~groundstation.runtime.autopilot_sitl.start_sitl`); None: real
            vehicles, or ``sim``.
        sitl_args: Extra command-line arguments of what ``sitl`` starts.
        sim: A simulator already running for this mission (a test that injects faults
            into it); it stays open when the flight is left. Not with ``sitl``.
        log_path: Write the flight to this MCAP file.
        log_extra: More run metadata for the log.
        announce: Called with a line for each thing started that an operator should
            know of (the SITL instances and where their logs are).
        **station_kwargs: Passed to :class:`Station` (``progress``, ``stop``,
            ``interactive``, ``clock``, ``controllers``, ...).

    Raises:
        ConfigError: A mission the simulators cannot stand in for.
        ValueError: ``sitl`` and ``sim`` both given.
    """
    if sitl is not None and sim is not None:
        raise ValueError("give sitl (start the simulators) or sim (one running), not both")
    say = announce or (lambda _line: None)
    with ExitStack() as stack:
        if sitl is not None:
            what = "simulated vehicles" if sitl == "sim" else f"real {sitl} SITL instances"
            say(f"starting {len(mission.vehicles)} {what}")
            sim = start_sitl(mission, sitl, extra_args=list(sitl_args))
            stack.callback(sim.close)
        if isinstance(sim, AutopilotSitlProcess):
            mission = sitl_mission(mission, sim.autopilot)  # where its relays listen
            for vid, (sysid, address, home, workdir) in sim.vehicles.items():
                say(f"{vid}: sysid {sysid} on {address}, home {home}, logs in {workdir}")
        log = None
        if log_path is not None:
            log = flight_log(log_path, mission, log_extra)
            stack.callback(log.close)
        bridges = make_bridges(mission)
        poses = make_pose_source(mission, bridges)
        if poses is not None:
            poses.start()
            stack.callback(poses.close)
        station = Station(mission, bridges, log=log, poses=poses, **station_kwargs)
        start_obstacle_with_flock(sim, mission, station.phases["flock"])
        yield Flight(mission, station, bridges, sim, log, poses)
