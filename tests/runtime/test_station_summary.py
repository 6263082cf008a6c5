"""What the station's summary says of a flight whose flock came below its floor."""

from __future__ import annotations

from groundstation.missions import resolve_mission
from groundstation.runtime.compose import make_bridges
from groundstation.runtime.station import Station


def test_separation_below_the_floor_is_a_problem_of_the_flight_not_a_clean_completion() -> None:
    mission = resolve_mission("sitl-4")
    station = Station(mission, make_bridges(mission), pin_cpu=False)
    try:
        assert station.problems() == ()
        station.figures.separation(1.25, station.separation_floor_m)  # as a cycle counts it
        station.figures.violations = 12
        problems = station.problems()
        assert problems == ("separation below the floor 1.40 m in 12 cycles (closest 1.25 m)",)
    finally:
        station.close()
