"""Real ArduCopter and PX4 SITL flown by ``groundstation run``, each fleet and its stations
in one private network namespace (loopback only).

Every test here is marked ``autopilot`` and skips, with the reason, where the SITL builds
(``ARDUPILOT_SITL`` / ``PX4_SITL``, else ``../shared/``) or private network namespaces are
not available. A fleet boots once per module where its tests can share it (ArduCopter
with a fast boot: ready in ~5 s instead of ~41 s, then every flight at speed 1), flights
are short, and every wait is bounded.

What the tests assert comes from two independent sources: the station's flight log
(what it saw and did, every cycle) and what each autopilot itself reported on the
fleet's monitor link (GLOBAL_POSITION_INT, HEARTBEAT, EXTENDED_SYS_STATE), which a cut
station link does not silence.
"""

from __future__ import annotations

import math
import os
import queue
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.control.model import DoubleIntegrator, lemma1_bounds
from groundstation.log.mcap_log import iter_channel_messages
from groundstation.missions import Mission, load_mission
from groundstation.runtime.autopilot_sitl import (
    AutopilotSitlProcess,
    PrivateNetwork,
    ReportedFlight,
    autopilot_missing,
    private_network_missing,
    read_reports,
    reported_flight,
    world_origin,
)
from tests.runtime.test_cli_run import _write_toml

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
MAV_LANDED_STATE_ON_GROUND = 1
LINE_TIMEOUT_S = 120.0  # the longest a station takes between two progress lines
FLIGHT_TIMEOUT_S = 240.0  # the longest a test flight takes from start to summary


SPEED_TOLERANCE_MPS = 0.05
"""How far above v̄ an autopilot's own GLOBAL_POSITION_INT velocity may go (its
estimate's noise at rest is about 0.01 m/s; the issue measured 0.11–0.16 m/s over)."""


def demanding(data: dict[str, Any]) -> None:
    """The reference runs near v̄ from a start ahead of the flock: the vehicles must fly
    at v̄ to catch up, so the speed limit is tested, not just respected by a slow flock."""
    data["reference"]["velocity_mps"] = [0.9, 0.0]
    x, y = data["reference"]["position_m"]
    data["reference"]["position_m"] = [x + 3.0, y]


def require(autopilot: str) -> None:
    """Skip the test (with the reason) where ``autopilot``'s SITL cannot run here."""
    reason = autopilot_missing(autopilot)  # type: ignore[arg-type]
    if reason is not None:
        pytest.skip(reason)


@pytest.fixture(scope="session")
def network() -> Iterator[PrivateNetwork]:
    """One private network namespace for the session's fleets and stations."""
    reason = private_network_missing()
    if reason is not None:
        pytest.skip(reason)
    with PrivateNetwork() as net:
        yield net


def floor_m(mission: Mission) -> float:
    """r_n − α: the separation the controller guarantees (Lemma 1's α)."""
    f = mission.flock
    alpha = lemma1_bounds(DoubleIntegrator(f.dim, f.sample_time_s), mission.admm.epsilon).alpha_m
    return f.r_sep_m - alpha


TEST_ALTITUDE_M = 2.0
"""Tests take off to this instead of the examples' 3 m: about 3 s less per flight."""


def mission_file(
    example: str,
    folder: Path,
    *,
    flock_s: float,
    edit: Callable[[dict[str, Any]], None] | None = None,
) -> Path:
    """An example mission with a shorter flock at a lower altitude (and ``edit``
    applied), as a file."""
    data = tomllib.loads((EXAMPLES / example).read_text())
    data["mission"]["name"] = "test-" + data["mission"]["name"]
    for step in data["sequence"]:
        if step["action"] == "flock":
            step["duration_s"] = flock_s
        if step["action"] == "takeoff":
            step["altitude_m"] = TEST_ALTITUDE_M
    if edit is not None:
        edit(data)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / example
    _write_toml(path, data)
    load_mission(path)  # valid
    return path


# --------------------------------------------------------------------------- flights


@dataclass
class Flight:
    """What one ``groundstation run`` did: its output, exit code and flight log."""

    returncode: int
    out: str
    err: str
    log_path: Path
    _cycles: list[dict[str, Any]] = field(default_factory=list)

    def phases(self) -> dict[str, float]:
        """Unix time at which each mission step began (``/station/mission``)."""
        out = {}
        for m in iter_channel_messages(self.log_path, ["/station/mission"]):
            text = str(m.payload.get("text", ""))
            if text.startswith("step "):
                out.setdefault(text[5:], m.log_time_ns / 1e9)
        return out

    def flock_window(self) -> tuple[float, float]:
        """(start, end) Unix times of the flock step."""
        p = self.phases()
        assert "flock" in p and "land" in p, f"no flock step in the log: {p}\n{self.out}"
        return p["flock"], p["land"]

    def cycles(self) -> list[dict[str, Any]]:
        """Every cycle's ``/station/vehicles`` payload, with its Unix time as ``wall_s``."""
        if not self._cycles:
            for m in iter_channel_messages(self.log_path, ["/station/vehicles"]):
                self._cycles.append({**m.payload, "wall_s": m.log_time_ns / 1e9})
        return self._cycles

    def flock_separations_m(self) -> np.ndarray:
        """Per cycle of the flock step: the smallest horizontal distance between two
        airborne vehicles under the station's care (flocking or overridden), as the
        station saw them."""
        start, end = self.flock_window()
        out = []
        for c in self.cycles():
            if not start <= c["wall_s"] < end:
                continue
            xy = [
                v["position"][:2]
                for v in c["vehicles"]
                if v["status"] in ("flocking", "overridden")
                and v["position"] is not None
                and None not in v["position"][:2]
            ]
            if len(xy) >= 2:
                p = np.array(xy, dtype=float)
                i, j = np.triu_indices(len(p), 1)
                out.append(float(np.linalg.norm(p[i] - p[j], axis=1).min()))
        return np.array(out)

    def statuses(self) -> dict[str, str]:
        """Each vehicle's status in the last logged cycle."""
        return {v["id"]: v["status"] for v in self.cycles()[-1]["vehicles"]}


class StationRun:
    """``groundstation run ARGS --log LOG`` in the namespace, its output read as it comes.

    Always ends the process (SIGKILL if it outlives :meth:`finish`'s timeout).
    """

    def __init__(self, network: PrivateNetwork, *args: str, log: Path) -> None:
        self.log = log
        self.proc = subprocess.Popen(
            [
                *network.prefix,
                sys.executable,
                "-m",
                "groundstation",
                "run",
                *args,
                "--log",
                str(log),
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env={**os.environ, "COLUMNS": "200"},
        )
        self.lines: list[str] = []
        self._queue: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._err: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._read_err, daemon=True).start()
        self._ended = False

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._queue.put(line)
        self._queue.put(None)

    def _read_err(self) -> None:
        assert self.proc.stderr is not None
        self._err.extend(self.proc.stderr)

    def _next(self, timeout_s: float) -> str | None:
        try:
            line = self._queue.get(timeout=max(timeout_s, 0.01))
        except queue.Empty:
            return None
        if line is None:
            self._ended = True
            return None
        self.lines.append(line)
        return line

    def wait_for(self, text: str, timeout_s: float = LINE_TIMEOUT_S) -> str:
        """The first output line containing ``text``.

        Raises:
            AssertionError: The station ended or went quiet first (with its output).
        """
        deadline = time.monotonic() + timeout_s
        while not self._ended and time.monotonic() < deadline:
            line = self._next(deadline - time.monotonic())
            if line is not None and text in line:
                return line
        self.kill()
        raise AssertionError(
            f"no line with {text!r} from the station:\n" + "".join(self.lines) + "".join(self._err)
        )

    def finish(self, timeout_s: float = FLIGHT_TIMEOUT_S) -> Flight:
        """Wait for the station to end; what it did."""
        deadline = time.monotonic() + timeout_s
        while not self._ended and time.monotonic() < deadline:
            self._next(deadline - time.monotonic())
        try:
            code = self.proc.wait(max(deadline - time.monotonic(), 1.0))
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError("the station did not end:\n" + "".join(self.lines)) from None
        return Flight(code, "".join(self.lines), "".join(self._err), self.log)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10.0)

    def __enter__(self) -> StationRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.kill()


def fly(network: PrivateNetwork, *args: str, log: Path) -> Flight:
    """One ``groundstation run`` from start to summary."""
    with StationRun(network, *args, log=log) as run:
        return run.finish()


# --------------------------------------------------------------------------- fleets


@dataclass
class Fleet:
    """A running fleet and the mission file it was started for."""

    process: AutopilotSitlProcess
    mission_path: Path
    mission: Mission

    def workdirs(self) -> dict[str, Path]:
        return {vid: self.process.workdir(vid) for vid in self.process.vehicles}

    def state(self) -> dict[str, dict[str, Any]]:
        """Each vehicle's state (the ``state`` command), by id."""
        return {v["id"]: v for v in self.process.state()["vehicles"]}

    def reported(self, since_wall_s: float, until_wall_s: float) -> ReportedFlight:
        """The autopilots' own account of a window of a flight."""
        return reported_flight(
            self.workdirs(), world_origin(self.mission), since_wall_s, until_wall_s
        )

    def set_parameter(self, name: str, value: float) -> None:
        """Set one parameter on every vehicle (checked against the echo)."""
        for vid in self.process.vehicles:
            reply = self.process.command(f"param {vid} {name} {value:g}", timeout_s=25.0)
            assert math.isclose(float(reply.split()[-1]), value), reply


def start_fleet(
    network: PrivateNetwork,
    mission_path: Path,
    autopilot: str,
    workdir: Path,
    parameters: Mapping[str, float] | None = None,
) -> AutopilotSitlProcess:
    """A fleet for the mission in the namespace, every EKF ready."""
    return AutopilotSitlProcess(
        load_mission(mission_path),
        autopilot,  # type: ignore[arg-type]
        prefix=network.prefix,
        workdir=workdir,
        parameters=parameters,
        fast_boot=True,
        wait_ready=True,
        start_timeout_s=90.0,
    )


def not_landed_and_disarmed(state: Mapping[str, Mapping[str, Any]]) -> dict[str, str]:
    """Vehicles that do not report themselves landed and disarmed, with what they report."""
    out = {}
    for vid, v in state.items():
        r = v["report"]
        if r["armed"] or r["landed_state"] != MAV_LANDED_STATE_ON_GROUND:
            out[vid] = f"armed={r['armed']} landed_state={r['landed_state']} mode={r['mode']}"
    return out


def wait_until(
    condition: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.25
) -> None:
    """Poll ``condition`` until it holds, at most ``timeout_s``.

    Raises:
        AssertionError: It did not hold in time (naming ``what``).
    """
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s:g} s: {what}")
        time.sleep(poll_s)


def last_reports(workdir: Path) -> dict[str, dict[str, Any]]:
    """The last record of each type in a vehicle's ``reports.jsonl``."""
    out: dict[str, dict[str, Any]] = {}
    for r in read_reports(workdir):
        out[r["type"]] = r
    return out
