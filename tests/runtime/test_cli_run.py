"""``groundstation run`` as an operator uses it: a broken mission is refused before
anything connects; SIGTERM mid-flight lands every vehicle and closes the log."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest

from groundstation.log.mcap_log import read_flight_log
from tests.runtime.conftest import ROOT, mission_data


def _write_toml(path: Path, data: dict) -> None:
    lines: list[str] = []

    def value(v: object) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        return repr(v)

    for key, table in data.items():
        if isinstance(table, list):
            for item in table:
                lines.append(f"[[{key}]]")
                lines += [f"{k} = {value(v)}" for k, v in item.items()]
        else:
            lines.append(f"[{key}]")
            lines += [f"{k} = {value(v)}" for k, v in table.items()]
    path.write_text("\n".join(lines) + "\n")
    tomllib.loads(path.read_text())  # the helper writes valid TOML


def _groundstation(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "groundstation", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "COLUMNS": "200"},
    )


def test_a_mission_with_a_mistake_is_refused_before_anything_connects(tmp_path: Path) -> None:
    data = mission_data()
    data["vehicles"][1]["adress"] = data["vehicles"][1].pop("address")
    path = tmp_path / "broken.toml"
    _write_toml(path, data)
    proc = _groundstation("run", str(path), "--sitl", "--log", str(tmp_path / "x.mcap"))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert str(path) in err and "vehicles[1].adress" in err
    assert "starting" not in out  # no simulated vehicle was started, nothing connected
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.slow
def test_sigterm_in_flight_lands_every_vehicle_and_closes_the_log(tmp_path: Path) -> None:
    data = mission_data(flock_s=60.0)
    path = tmp_path / "mission.toml"
    _write_toml(path, data)
    log = tmp_path / "flight.mcap"
    proc = _groundstation(
        "run", str(path), "--sitl", "--sitl-arg=--ready-after", "--sitl-arg=1.0", "--log", str(log)
    )
    lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                break
            if line is None:
                break
            seen.append(line)
            if "vehicles at" in line:  # all up: now stop it mid-flight
                proc.send_signal(signal.SIGTERM)
                break
        else:
            pytest.fail("the vehicles never took off:\n" + "".join(seen))
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    while True:
        try:
            line = lines.get(timeout=5.0)
        except queue.Empty:
            break
        if line is None:
            break
        seen.append(line)
    text = "".join(seen)
    assert "signal SIGTERM: landing every vehicle" in text, text
    assert proc.returncode == 1  # stopped early, not completed
    assert "ended early (stop requested)" in text
    flight = read_flight_log(log)  # finished and readable
    assert flight.metadata["scenario"] == data["mission"]["name"]
    for row in text.splitlines():
        if row.strip().startswith("│ v"):
            cells = [c.strip() for c in row.split("│")]
            assert cells[4] == "yes" and cells[5] == "no", row  # landed, disarmed
