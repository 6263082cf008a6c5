"""What ``groundstation tui`` runs: the composition root of a dashboard session.

Live: mission → (simulated vehicles) → bridges → station, flown by ``Station.fly``
on its own thread while the dashboard runs on the main thread; quitting the
dashboard asks the station to stop (it lands every airborne vehicle). Replay: a log
→ :class:`~groundstation.tui.replay.ReplaySource` → the dashboard.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Final

from groundstation.errors import ConfigError, GroundStationError

if TYPE_CHECKING:
    from groundstation.control.types import FloatArray
    from groundstation.runtime.station import FlightSummary

OPERATOR_METHODS: Final = (
    "snapshot",
    "proceed",
    "pause",
    "resume",
    "hold",
    "land",
    "request_estop",
    "request_kill",
    "confirm_kill",
    "set_reference_velocity",
)
"""The :class:`~groundstation.runtime.snapshot.OperatorControls` methods the dashboard calls."""


def missing_operator_methods(obj: object) -> list[str]:
    """The :data:`OPERATOR_METHODS` that ``obj`` (a class or an instance) lacks."""
    return [name for name in OPERATOR_METHODS if not callable(getattr(obj, name, None))]


def _fence_of_mission(name_or_path: str) -> FloatArray | None:
    from groundstation.missions import resolve_mission

    if name_or_path.startswith("<builtin:") and name_or_path.endswith(">"):
        name_or_path = name_or_path[len("<builtin:") : -1]
    mission = resolve_mission(name_or_path)
    return None if mission.fence is None else mission.fence.polygon_enu_m


def run_replay(log_path: Path, *, mission: str | None = None, paused: bool = False) -> None:
    """Replay a flight log in the dashboard until the operator quits.

    Args:
        log_path: The MCAP log (from ``simulate`` or ``run``).
        mission: Mission file or name whose geofence to draw; default the mission
            recorded in the log's metadata, if it can still be found.
        paused: Start paused at the beginning.

    Raises:
        LogFormatError: Not a flight log.
        ConfigError: ``mission`` given but not loadable.
    """
    from groundstation.log.mcap_log import read_run_metadata
    from groundstation.tui.app import DashboardApp
    from groundstation.tui.replay import ReplaySource

    fence = None
    if mission is not None:
        fence = _fence_of_mission(mission)
    else:
        source = read_run_metadata(log_path).get("mission_source")
        if source:
            try:
                fence = _fence_of_mission(source)
            except ConfigError:
                fence = None  # the mission file moved: the map simply has no fence
    replay = ReplaySource.from_path(log_path, fence_polygon_m=fence)
    DashboardApp(replay, start_playing=not paused).run()


def run_live(
    mission_name: str,
    *,
    sitl: str | None = None,
    sitl_args: Sequence[str] = (),
    log_path: Path | None = None,
) -> FlightSummary | None:
    """Fly a mission with the dashboard; returns the flight summary (None if not flown).

    ``sitl`` starts what stands in for the vehicles first (``"sim"``, ``"ardupilot"``,
    ``"px4"``: :func:`~groundstation.runtime.autopilot_sitl.start_sitl`), None nothing.

    Raises:
        GroundStationError: The station does not offer the operator interface, the
            mission is invalid, or the flight raised.
    """
    from groundstation.missions import resolve_mission
    from groundstation.runtime.flight import assemble_flight
    from groundstation.runtime.station import Station
    from groundstation.tui.app import DashboardApp, FlightEnded
    from groundstation.tui.live import LiveSource

    missing = missing_operator_methods(Station)
    if missing:
        raise GroundStationError(
            "this build's Station has no operator interface yet (missing "
            + ", ".join(missing)
            + "); use 'groundstation run' or 'groundstation tui --replay LOG'"
        )
    mission = resolve_mission(mission_name)
    stop = threading.Event()
    with assemble_flight(
        mission, sitl=sitl, sitl_args=sitl_args, log_path=log_path, stop=stop, interactive=True
    ) as assembled:
        station, mission = assembled.station, assembled.mission
        source = LiveSource(
            station,
            sequence=tuple(step.action for step in mission.sequence),
            kill_window_s=min(3.0, mission.interlocks.kill_confirm_s),
            max_speed_mps=mission.flock.max_speed_mps,
        )
        app = DashboardApp(source)
        outcome: list[FlightSummary] = []
        failure: list[BaseException] = []

        def fly() -> None:
            try:
                outcome.append(station.fly())
                reason = outcome[0].reason or "completed"
                app.post_message(FlightEnded(f"flight ended: {reason}"))
            except BaseException as e:  # re-raised on the main thread below
                failure.append(e)
                app.post_message(FlightEnded(f"flight failed: {type(e).__name__}: {e}"))

        flight = threading.Thread(target=fly, name="station", daemon=True)
        flight.start()
        try:
            app.run()
        finally:
            stop.set()  # the station lands whatever is airborne and returns
            flight.join()
    if failure:
        raise failure[0]
    return outcome[0] if outcome else None


__all__ = ["OPERATOR_METHODS", "missing_operator_methods", "run_live", "run_replay"]
