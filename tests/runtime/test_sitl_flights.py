"""Whole missions flown through the MAVLink bridge against simulated vehicles that run
as a separate process over UDP, as an operator would test before a flight."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.log.mcap_log import iter_channel_messages, read_flight_log
from groundstation.runtime.gap import TOPIC_COST_GAP
from groundstation.runtime.records import TOPIC_GUARANTEES
from groundstation.runtime.station import FlightSummary
from groundstation.tui.replay import ReplaySource
from tests.runtime.conftest import fly, make_mission, mission_data, sitl

pytestmark = pytest.mark.slow


def _check_flight(summary: FlightSummary, state: dict, n: int) -> None:
    assert summary.completed, summary.reason
    assert all(v.took_off for v in summary.vehicles)
    assert summary.separation_violations == 0
    assert summary.min_separation_m >= summary.separation_floor_m
    vehicles = state["vehicles"]
    assert len(vehicles) == n
    for v in vehicles:
        assert v["landed"] and not v["armed"], v
    for v in summary.vehicles:
        assert v.setpoints_sent > 0 and v.flock_cycles > 0, v


def _followed_the_reference(log: Any) -> None:
    """The flock went where its reference went: over the flocking cycles its centroid
    moved at least half as far as the reference, the same way."""
    flocking = np.flatnonzero(log.iterations >= 1)
    assert flocking.size > 0  # cycles with a DMPC step
    first, last = flocking[0], flocking[-1]
    ref = log.reference_position_m[last] - log.reference_position_m[first]
    flock = np.nanmean(log.position_m[last] - log.position_m[first], axis=0)
    assert float(np.linalg.norm(ref)) > 1.0, ref
    assert float(flock @ ref) >= 0.5 * float(ref @ ref), (flock, ref)


def test_four_signed_vehicles_take_off_flock_past_the_obstacle_and_land(tmp_path: Path) -> None:
    data = mission_data("sitl-4.toml", flock_s=14.0)
    data["reference"]["velocity_mps"] = [0.8, 0.0]
    data["obstacles"][0]["position_m"] = [7.25, 1.75]
    data["signing"] = {"key_hex": "5a" * 32}
    mission = make_mission(data)
    with sitl(mission) as proc:
        _, summary = fly(mission, tmp_path / "flight.mcap")
        state = proc.state()
    _check_flight(summary, state, 4)
    assert summary.min_obstacle_distance_m >= mission.obstacles[0].radius_m - 0.1
    log = read_flight_log(tmp_path / "flight.mcap")
    _followed_the_reference(log)
    assert log.k.size > np.count_nonzero(log.iterations >= 1)  # takeoff and landing too
    final_x = np.nanmean(log.position_m[-1, :, 0])
    assert final_x > mission.obstacles[0].position_m[0] + 1.0  # the flock went past it
    _check_guarantees(tmp_path / "flight.mcap", mission.flock.r_sep_m, summary.separation_floor_m)


def _check_guarantees(path: Path, r_sep_m: float, floor_m: float) -> None:
    """What the operator is shown of the control core: the separation the safety filter
    guarantees each step, what holds for the mission's numbers, and the cost gap to a
    centralized solve sampled in the background."""
    log = read_flight_log(path)
    bounds = log.separation_bound_m[log.iterations >= 1]
    assert np.isfinite(bounds).mean() > 0.9
    # r_n by construction from where the vehicles are: a step that starts a few
    # millimetres off the plan committed for it (the velocity loop's tracking error) can
    # start a pair inside their halves, and the bound says so; never below the floor.
    assert np.nanmin(bounds) >= floor_m
    assert np.nanmedian(bounds) >= r_sep_m
    topics = (TOPIC_GUARANTEES, TOPIC_COST_GAP)
    messages = list(iter_channel_messages(path, topics))
    promised = [m.payload for m in messages if m.topic == TOPIC_GUARANTEES]
    assert len(promised) == 1 and promised[0]["safety_filter"] is True
    assert promised[0]["assumption2_holds"] is True  # sitl-4 is designed for it
    gaps = [m.payload for m in messages if m.topic == TOPIC_COST_GAP]
    assert len(gaps) >= 3 and all(g["centralized_cost"] is not None for g in gaps)
    last = ReplaySource.from_path(path).snapshot_at(
        float(log.t_s[np.flatnonzero(log.iterations)[-1]])
    )
    assert math.isfinite(last.separation_bound_m) and math.isfinite(last.cost_gap)
    assert any(line.startswith("Lemma 1") for line in last.guarantees)


def test_ten_vehicles_take_off_flock_past_the_obstacle_and_land(tmp_path: Path) -> None:
    data = mission_data("sitl-10.toml", flock_s=14.0)
    data["reference"]["velocity_mps"] = [0.8, 0.0]
    mission = make_mission(data)
    with sitl(mission) as proc:
        station, summary = fly(mission, tmp_path / "flight.mcap")
        state = proc.state()
    _check_flight(summary, state, 10)
    # The default (mission.controller_processes = 0): one controller process per CPU.
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    assert station.controller_processes == min(cpus, 10)
    log = read_flight_log(tmp_path / "flight.mcap")
    assert log.position_m.shape[1] == 10
    _followed_the_reference(log)


def test_an_unsigned_station_cannot_arm_a_signing_vehicle() -> None:
    mission = make_mission(mission_data("sitl-4.toml"))
    with sitl(mission, "--signing-key", "11" * 32) as proc:
        _, summary = fly(mission)
        state = proc.state()
    assert not summary.completed
    assert not any(v.took_off for v in summary.vehicles)
    for v in state["vehicles"]:
        assert not v["armed"] and v["landed"]
