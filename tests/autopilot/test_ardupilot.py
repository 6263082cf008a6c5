"""Real ArduCopter SITL: three vehicles at three homes flown by ``groundstation run`` from
connect to disarm, and a link cut to one of them, with and without the GCS failsafe the
mission requires."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.geodesy import geodetic_to_enu
from groundstation.missions import Mission, load_mission
from groundstation.runtime.autopilot_sitl import (
    PrivateNetwork,
    read_positions,
    read_reports,
    reported_flight,
    world_origin,
)
from groundstation.runtime.sitl import mission_parameters
from tests.autopilot.conftest import (
    SPEED_TOLERANCE_MPS,
    Fleet,
    StationRun,
    demanding,
    floor_m,
    fly,
    last_reports,
    mission_file,
    not_landed_and_disarmed,
    require,
    start_fleet,
    wait_until,
)

pytestmark = pytest.mark.autopilot

FS_GCS_TIMEOUT_S = 5.0  # ArduCopter's default GCS failsafe delay
GCS_HEARTBEAT_PERIOD_S = 1.0  # the failsafe counts from the station's last heartbeat


def guid_timeout_s(mission: Mission) -> float:
    """The GUID_TIMEOUT the mission's vehicles fly with (the example requires one)."""
    return mission_parameters(mission, "ardupilot")["GUID_TIMEOUT"]


def test_three_arducopters_at_three_homes_fly_from_connect_to_disarm(
    network: PrivateNetwork, tmp_path: Path
) -> None:
    require("ardupilot")
    path = mission_file("ardupilot-3.toml", tmp_path, flock_s=8.0, edit=demanding)
    mission = load_mission(path)
    fleet_dir = tmp_path / "fleet"
    flight = fly(
        network,
        str(path),
        "--sitl",
        "ardupilot",
        "--sitl-arg=--fast-boot",
        f"--sitl-arg=--workdir={fleet_dir}",
        log=tmp_path / "flight.mcap",
    )
    assert flight.returncode == 0, flight.out + flight.err
    assert "flight test-ardupilot-3: completed" in flight.out
    floor = floor_m(mission)
    # the station's view, every cycle of the flock
    separations = flight.flock_separations_m()
    assert separations.size >= 0.9 * 8.0 / mission.flock.sample_time_s
    assert separations.min() >= floor, (separations.min(), floor)
    # the autopilots' own account of the same window
    workdirs = {
        v.vehicle_id: fleet_dir / f"{i}-{v.vehicle_id}" for i, v in enumerate(mission.vehicles)
    }
    start, end = flight.flock_window()
    phases = flight.phases()
    reported = reported_flight(workdirs, world_origin(mission), start, end)
    distance, a, b, at = reported.closest()
    assert distance >= floor, (
        f"{a} and {b} {distance:.2f} m apart at t = {at:.1f} s (floor {floor:.2f})"
    )
    v_max = mission.flock.max_speed_mps
    assert reported.top_speed_mps <= v_max + SPEED_TOLERANCE_MPS, dict(
        zip(reported.vehicles, reported.speed_mps.round(3), strict=True)
    )
    assert reported.top_speed_mps >= 0.85 * v_max  # the flock did fly at its limit
    for vid, workdir in workdirs.items():
        last = last_reports(workdir)
        assert last["heartbeat"]["armed"] is False, (vid, last["heartbeat"])
        assert last["landed"]["state"] == 1, (vid, last["landed"])  # MAV_LANDED_STATE_ON_GROUND
        # each stood where the mission says: at its start_m when the station armed it
        first = read_positions(workdir, phases["arm"], phases["takeoff"])[0]
        spec = mission.vehicles[list(workdirs).index(vid)]
        east_north = geodetic_to_enu(first.place, world_origin(mission))[:2]
        assert np.linalg.norm(east_north - spec.start_enu_m) < 0.5, (vid, east_north)


# --------------------------------------------------------------------------- link cut


@pytest.fixture
def fleet(network: PrivateNetwork, tmp_path: Path) -> Iterator[Fleet]:
    """Three fresh ArduCopters at their homes (a fast boot: ~5 s).

    One fleet per flight: a flown vehicle lands where the flock took it, and pre-arm
    rightly refuses it for a mission that expects it at its ``start_m``."""
    require("ardupilot")
    path = mission_file("ardupilot-3.toml", tmp_path, flock_s=12.0)
    with start_fleet(network, path, "ardupilot", tmp_path / "fleet") as process:
        yield Fleet(process, path, load_mission(path))


def _modes(workdir: Path, since_wall_s: float, until_wall_s: float) -> list[str]:
    return [
        r["mode"]
        for r in read_reports(workdir)
        if r["type"] == "heartbeat" and since_wall_s <= r["wall_s"] <= until_wall_s
    ]


def _cut_flight(
    network: PrivateNetwork,
    fleet: Fleet,
    mission: Path,
    log: Path,
    victim: str,
    *,
    cut_until: str,
) -> tuple[Any, float, float]:
    """Fly ``mission`` on the shared fleet and cut ``victim``'s link once the flock flies;
    restore it when ``cut_until`` says (``"hovering"``: the autopilot reports it
    stopped; ``"disarmed"``: it reports itself landed and disarmed)."""
    with StationRun(network, str(mission), log=log) as run:
        run.wait_for("all 3 vehicles at")
        run.wait_for("flocking=3")
        cut_wall = time.time()
        fleet.process.command(f"cut {victim}")
        run.wait_for(f"interlock link_loss {victim}")

        def stopped() -> bool:
            r = fleet.state()[victim]["report"]
            vn, ve, _ = r["velocity_ned_mps"]
            return time.time() > cut_wall + guid_timeout_s(fleet.mission) + 4.0 and bool(
                np.hypot(vn, ve) < 0.1
            )

        def disarmed() -> bool:
            r = fleet.state()[victim]["report"]
            return not r["armed"] and r["landed_state"] == 1

        wait_until(stopped if cut_until == "hovering" else disarmed, 40.0, f"{victim} {cut_until}")
        restore_wall = time.time()
        fleet.process.command(f"restore {victim}")
        flight = run.finish()
    return flight, cut_wall, restore_wall


def _check_the_others_flew_on(fleet: Fleet, flight: Any, victim: str) -> None:
    floor = floor_m(fleet.mission)
    start, end = flight.flock_window()
    others = [v.vehicle_id for v in fleet.mission.vehicles if v.vehicle_id != victim]
    # the station flew the others as a flock to the end of the step ...
    late = [c for c in flight.cycles() if start + 0.5 * (end - start) <= c["wall_s"] < end]
    assert late, "no cycles in the second half of the flock"
    for c in late:
        status = {v["id"]: v["status"] for v in c["vehicles"]}
        assert all(status[o] == "flocking" for o in others), status
        assert status[victim] != "flocking", status  # ... and not the lost one
    separations = flight.flock_separations_m()
    assert separations.min() >= floor, (separations.min(), floor)
    # As the autopilots reported themselves: every pair, the lost vehicle's too (the
    # station keeps r_n + mission.uncontrolled_margin_m around a vehicle it does not steer).
    reported = fleet.reported(start, end)
    distance, a, b, at = reported.closest()
    assert distance >= floor, f"{a} and {b} {distance:.2f} m apart at t = {at:.1f} s"
    assert not not_landed_and_disarmed(fleet.state())


def test_a_cut_link_without_a_gcs_failsafe_leaves_the_vehicle_hovering_and_the_others_flocking(
    network: PrivateNetwork, fleet: Fleet, tmp_path: Path
) -> None:
    fleet.set_parameter("FS_GCS_ENABLE", 0)  # ArduCopter's default: no GCS failsafe
    flight, cut, restore = _cut_flight(
        network, fleet, fleet.mission_path, tmp_path / "flight.mcap", "c2", cut_until="hovering"
    )
    # the autopilot: GUIDED throughout, its last setpoint dropped after GUID_TIMEOUT
    c2 = fleet.process.workdir("c2")
    assert set(_modes(c2, cut, restore)) <= {"GUIDED"}, _modes(c2, cut, restore)
    hovering = read_positions(c2, cut + guid_timeout_s(fleet.mission) + 3.0, restore)
    assert hovering and max(p.horizontal_speed_mps for p in hovering) < 0.2
    # the station: the vehicle lost (link loss: LAND, sent once the link came back)
    assert "interlock link_loss c2: LAND" in flight.out
    assert flight.statuses()["c2"] == "landed", flight.out
    _check_the_others_flew_on(fleet, flight, "c2")


def test_the_gcs_failsafe_a_mission_requires_is_checked_and_lands_a_cut_vehicle_by_itself(
    network: PrivateNetwork, fleet: Fleet, tmp_path: Path
) -> None:
    def require_land_failsafe(data: dict[str, Any]) -> None:
        data["parameters"]["ardupilot"]["FS_GCS_ENABLE"] = 5  # 5: LAND

    path = mission_file(
        "ardupilot-3.toml", tmp_path / "m", flock_s=14.0, edit=require_land_failsafe
    )
    # ArduCopter's default (0, no GCS failsafe): pre-arm refuses, naming the parameter
    refused = fly(network, str(path), log=tmp_path / "refused.mcap")
    assert refused.returncode == 1, refused.out
    assert "pre-arm" in refused.out and "FS_GCS_ENABLE" in refused.out, refused.out
    assert not any(v["report"]["armed"] for v in fleet.state().values())
    # set as the mission requires: it flies, and a cut vehicle lands by itself
    fleet.set_parameter("FS_GCS_ENABLE", 5)
    flight, cut, restore = _cut_flight(
        network, fleet, path, tmp_path / "flight.mcap", "c2", cut_until="disarmed"
    )
    c2 = fleet.process.workdir("c2")
    modes = _modes(c2, cut, restore)
    assert "LAND" in modes, modes  # the autopilot's own failsafe, with no station to hear
    landing = next(
        r["wall_s"]
        for r in read_reports(c2)
        if r["type"] == "heartbeat" and r["mode"] == "LAND" and r["wall_s"] >= cut
    )
    # after FS_GCS_TIMEOUT from the station's last heartbeat, not before
    assert landing - cut >= FS_GCS_TIMEOUT_S - GCS_HEARTBEAT_PERIOD_S - 0.2, landing - cut
    assert "interlock link_loss c2" in flight.out
    _check_the_others_flew_on(fleet, flight, "c2")
