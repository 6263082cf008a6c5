"""Readiness you can follow: while the station waits for the estimators it says, per
vehicle, what each still lacks and how long it has waited; a timeout names it too."""

from __future__ import annotations

import re

from groundstation.geodesy import DEFAULT_WORLD_ORIGIN
from tests.runtime.conftest import fly, make_mission, mission_data, sitl

_WAITING = re.compile(r"waiting for (\d) of 4 vehicles to be ready \((\d+) s of ([\d.]+) s\): (.*)")


def _connect_and_prearm(ready_timeout_s: float) -> dict:
    data = mission_data("sitl-4.toml")
    data["mission"]["ready_timeout_s"] = ready_timeout_s
    data["sequence"] = [{"action": "connect"}, {"action": "prearm"}]
    # A world origin of its own: the station need not wait for an anchor vehicle's EKF
    # origin first, so the wait for the estimators is the one these tests watch.
    origin = DEFAULT_WORLD_ORIGIN
    data["world"] = {
        "origin_lla": [origin.latitude_deg, origin.longitude_deg, origin.altitude_amsl_m]
    }
    return data


def test_the_wait_for_the_estimators_says_what_each_vehicle_lacks(lines: list[str]) -> None:
    mission = make_mission(_connect_and_prearm(30.0))
    with sitl(mission, "--ready-after", "4.0"):
        _, summary = fly(mission, progress=lines.append, progress_interval_s=0.5)
    assert summary.completed, summary.reason
    waiting = [m for line in lines if (m := _WAITING.search(line))]
    assert waiting, lines
    first = waiting[0]
    assert first.group(1) == "4" and first.group(3) == "30"
    # Vehicles that lack the same are named together: "v1, v2 lack ...; v3 lacks ...".
    lacking = [re.split(r" lacks? ", part, maxsplit=1) for part in first.group(4).split("; ")]
    named = sorted(vid for who, _ in lacking for vid in who.split(", "))
    assert named == ["v1", "v2", "v3", "v4"]
    for _, what in lacking:
        assert "EKF: no absolute horizontal position" in what, first[0]
        assert "EKF: constant-position mode (no position aiding)" in what
        assert "GPS: no fix" in what  # without a position, the GPS says why
    seconds = [int(m.group(2)) for m in waiting]
    assert seconds == sorted(seconds) and seconds[-1] >= 2  # it counts the wait up
    assert any("pre-arm checks passed" in line for line in lines)


def test_a_readiness_timeout_names_what_is_missing(lines: list[str]) -> None:
    mission = make_mission(_connect_and_prearm(1.0))
    with sitl(mission, "--ready-after", "20.0"):
        _, summary = fly(mission, progress=lines.append)
    assert not summary.completed
    assert summary.reason.startswith("not ready: v1 (")
    assert "not ready after 1 s: " in summary.reason
    assert "EKF: constant-position mode (no position aiding)" in summary.reason
    assert "EKF flags 0x" in summary.reason
    assert all(f"{vid} (" in summary.reason for vid in ("v1", "v2", "v3", "v4"))
