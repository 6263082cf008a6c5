"""Flights with a CPU hog beside the station: the safety filter keeps r_n − α anyway.

A busy process per core takes CPU from the station's controllers, so ADMM stops early
and workers are late; separation must not depend on either (issue 15). The hog runs at
the station's own priority.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.runtime.conftest import fly, make_mission, mission_data, sitl
from tests.runtime.test_experiment_flight import _min_distances, experiment, fly_experiment

# Runs alone (tests/conftest.py): the module's tests on one xdist worker, one after another,
# behind one exclusive lock.
pytestmark = [
    pytest.mark.slow,
    pytest.mark.cpu_hog,
    pytest.mark.xdist_group("cpu_hog"),
    pytest.mark.usefixtures("cpus_alone"),
]

_HOG = "import time\nend = time.monotonic() + 300.0\nwhile time.monotonic() < end:\n    pass\n"


@contextmanager
def cpu_hog() -> Iterator[None]:
    """One busy process per CPU this process may use (each ends by itself after 300 s)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 2
    hogs = [subprocess.Popen([sys.executable, "-c", _HOG]) for _ in range(cpus)]
    try:
        yield
    finally:
        for h in hogs:
            h.kill()
        for h in hogs:
            h.wait(10.0)


def test_ten_vehicles_keep_the_floor_with_a_cpu_hog_beside_the_station(tmp_path: Path) -> None:
    mission = make_mission(mission_data("sitl-10.toml", flock_s=12.0))
    with sitl(mission) as proc, cpu_hog():
        _, summary = fly(mission, tmp_path / "flight.mcap")
        state = proc.state()
    assert summary.separation_violations == 0, summary
    assert summary.min_separation_m >= summary.separation_floor_m
    assert all(v["landed"] and not v["armed"] for v in state["vehicles"])


def test_the_experiment_keeps_the_floor_with_a_cpu_hog_beside_the_station() -> None:
    mission = experiment(flock_s=15.0)
    with cpu_hog():
        summary, state = fly_experiment(mission)
    _min_distances(summary, state)
    for cf in state["crazyflies"]:
        assert cf["landed"] and not cf["armed"], cf
