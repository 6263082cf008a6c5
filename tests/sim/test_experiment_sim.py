"""The experiment rig process: Crazyflies, their mocap stream and an obstacle, end to end.

The process is started as a parent would start it (``python -m sim.experiment``), its
stream is read with the project's own reader (:class:`bridges.mocap.SimStreamReader`)
and one Crazyflie is reached through cflib. Every wait reads frames or lines with a
deadline; nothing sleeps to wait for something; the process is always killed.
"""

from __future__ import annotations

import ast
import json
import math
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridges.crazyflie import CrazyflieBridge
from bridges.mocap import RawBody, RawFrame, SimStreamReader
from sim.crazyflie import CrazyflieConfig
from sim.experiment import (
    ExperimentRig,
    MovingObstacle,
    ObstacleConfig,
    execute_command,
    main,
    parse_obstacle,
)

ROOT = Path(__file__).resolve().parents[2]
START = (3.0, -1.0)
VELOCITY = (-0.5, 0.25)
HEIGHT = 0.6
RIG_ARGS = (
    "--crazyflies",
    "2",
    "--base-port",
    "0",
    "--mocap-port",
    "0",
    "--positions",
    "0,0;1,0",
    "--names",
    "cf1,cf2",
    "--obstacle",
    f"box:{START[0]},{START[1]}:{VELOCITY[0]},{VELOCITY[1]}",
    "--obstacle-height",
    str(HEIGHT),
)


class RigProcess:
    """``python -m sim.experiment`` with its stdout read line by line on a thread."""

    def __init__(self, *args: str, timeout_s: float = 15.0) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim.experiment", *args],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self._lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self.stderr: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()
        threading.Thread(target=self._pump_stderr, daemon=True).start()
        self.header: list[str] = []
        deadline = time.monotonic() + timeout_s
        while (line := self.line(deadline - time.monotonic())) != "ready":
            self.header.append(line)

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def _pump_stderr(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.stderr.append(line.rstrip("\n"))

    def line(self, timeout_s: float = 5.0) -> str:
        try:
            line = self._lines.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            pytest.fail(f"no line from sim.experiment within {timeout_s:g} s: {self.stderr}")
        if line is None:
            pytest.fail(f"sim.experiment ended (code {self.proc.poll()}): {self.stderr}")
        return line

    def command(self, text: str) -> str:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()
        return self.line()

    def state(self) -> dict[str, Any]:
        answer = self.command("state")
        assert answer.startswith("ok state {")
        out: dict[str, Any] = json.loads(answer.removeprefix("ok state "))
        return out

    @property
    def uris(self) -> dict[str, str]:
        return {w[1]: w[2] for w in (line.split() for line in self.header) if w[0] == "crazyflie"}

    @property
    def mocap_address(self) -> tuple[str, int]:
        (uri,) = [line.split()[1] for line in self.header if line.startswith("mocap ")]
        host, port = uri.removeprefix("udp://").split(":")
        return host, int(port)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5.0)
        for stream in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()


@pytest.fixture
def rig() -> Iterator[RigProcess]:
    process = RigProcess(*RIG_ARGS)
    try:
        yield process
    finally:
        process.kill()


@pytest.fixture
def stream(rig: RigProcess) -> Iterator[SimStreamReader]:
    reader = SimStreamReader(rig.mocap_address)
    reader.open()
    try:
        yield reader
    finally:
        reader.close()


def body(frame: RawFrame, name: str) -> RawBody | None:
    return next((b for b in frame.bodies if b.name == name), None)


def position(frame: RawFrame, name: str) -> np.ndarray:
    found = body(frame, name)
    assert found is not None, f"{name} not in frame {frame.frame_number}"
    return np.asarray(found.position_m)


def next_frame(reader: SimStreamReader, timeout_s: float = 1.0) -> RawFrame:
    frame = reader.read(timeout_s)
    if frame is None:
        pytest.fail(f"no mocap frame within {timeout_s:g} s")
    return frame


def frames_until(
    reader: SimStreamReader, predicate: Callable[[RawFrame], bool], timeout_s: float, what: str
) -> list[RawFrame]:
    """Every frame read up to and including the first that satisfies ``predicate``."""
    deadline = time.monotonic() + timeout_s
    out: list[RawFrame] = []
    while time.monotonic() < deadline:
        frame = reader.read(deadline - time.monotonic())
        if frame is None:
            break
        out.append(frame)
        if predicate(frame):
            return out
    pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")


def collect(reader: SimStreamReader, count: int) -> list[RawFrame]:
    frames = [next_frame(reader) for _ in range(count)]
    numbers = [f.frame_number for f in frames]
    first = numbers[0]
    assert first is not None and numbers == list(range(first, first + count))  # none lost
    return frames


def is_nan(frame: RawFrame, name: str) -> bool:
    return bool(np.isnan(position(frame, name)).all())


# ---------------------------------------------------------------------- the process


def test_prints_crazyflies_then_mocap_then_ready_and_a_state(rig: RigProcess) -> None:
    assert len(rig.header) == 3
    assert re.fullmatch(r"crazyflie cf1 udp://127\.0\.0\.1:\d+", rig.header[0])
    assert re.fullmatch(r"crazyflie cf2 udp://127\.0\.0\.1:\d+", rig.header[1])
    assert re.fullmatch(r"mocap udp://127\.0\.0\.1:\d+", rig.header[2])
    state = rig.state()
    cfs = state["crazyflies"]
    assert [c["name"] for c in cfs] == ["cf1", "cf2"]
    assert [c["uri"] for c in cfs] == [rig.uris["cf1"], rig.uris["cf2"]]
    assert cfs[0]["position_m"] == [0.0, 0.0, 0.0] and cfs[1]["position_m"] == [1.0, 0.0, 0.0]
    assert all(c["landed"] and not c["flying"] and not c["armed"] for c in cfs)
    assert all(not c["locked"] and c["velocity_mps"] == [0.0, 0.0, 0.0] for c in cfs)
    assert state["obstacle"] == {
        "name": "box",
        "position_m": [START[0], START[1], HEIGHT],
        "velocity_mps": [0.0, 0.0, 0.0],
        "moving": False,
    }
    assert state["mocap"]["port"] == rig.mocap_address[1]
    assert state["mocap"]["rate_hz"] == 100.0 and state["mocap"]["counts"]["frames_built"] >= 1


def test_quit_exits_zero_and_eof_does_not_but_sigterm_does(rig: RigProcess) -> None:
    assert rig.command("quit") == "ok quit"
    assert rig.proc.wait(5.0) == 0
    other = RigProcess("--crazyflies", "1", "--base-port", "0")
    try:
        assert other.proc.stdin is not None
        other.proc.stdin.close()  # end of input is not a quit
        with pytest.raises(subprocess.TimeoutExpired):
            other.proc.wait(0.5)
        other.proc.send_signal(signal.SIGTERM)
        assert other.proc.wait(5.0) == 0
    finally:
        other.kill()


# ---------------------------------------------------------------------- the mocap stream


def test_stream_carries_every_body_at_its_true_pose(
    rig: RigProcess, stream: SimStreamReader
) -> None:
    frames = collect(stream, 20)
    for frame in frames:
        assert sorted(b.name for b in frame.bodies) == ["box", "cf1", "cf2"]
        np.testing.assert_allclose(position(frame, "cf1"), [0.0, 0.0, 0.0])
        np.testing.assert_allclose(position(frame, "cf2"), [1.0, 0.0, 0.0])
        np.testing.assert_allclose(position(frame, "box"), [START[0], START[1], HEIGHT])
    gaps = np.diff([f.capture_time_s for f in frames])
    assert float(np.median(gaps)) == pytest.approx(0.01, abs=0.002)
    assert rig.state()["mocap"]["subscribers"] == 1


def test_obstacle_stands_still_until_obstacle_go_then_moves_at_its_velocity(
    rig: RigProcess, stream: SimStreamReader
) -> None:
    still = collect(stream, 20)
    assert all(np.array_equal(position(f, "box"), [*START, HEIGHT]) for f in still)
    assert rig.command("obstacle-go") == "ok obstacle-go"
    frames_until(stream, lambda f: position(f, "box")[0] < START[0] - 0.05, 2.0, "box to move")
    moving = collect(stream, 30)
    t = np.array([f.capture_time_s for f in moving])
    xyz = np.array([position(f, "box") for f in moving])
    assert np.polyfit(t, xyz[:, 0], 1)[0] == pytest.approx(VELOCITY[0], abs=0.02)
    assert np.polyfit(t, xyz[:, 1], 1)[0] == pytest.approx(VELOCITY[1], abs=0.02)
    np.testing.assert_allclose(xyz[:, 2], HEIGHT)
    # Heading along the velocity: q = (cos ψ/2, 0, 0, sin ψ/2).
    box = body(moving[-1], "box")
    assert box is not None and box.quaternion_wxyz is not None
    quaternion = box.quaternion_wxyz
    heading = 2.0 * math.atan2(quaternion[3], quaternion[0])
    assert heading == pytest.approx(math.atan2(VELOCITY[1], VELOCITY[0]))
    obstacle = rig.state()["obstacle"]
    assert obstacle["moving"] and obstacle["velocity_mps"] == [*VELOCITY, 0.0]
    last_x = xyz[-1, 0]
    assert rig.command("obstacle-go") == "ok obstacle-go"  # again: no restart
    assert position(next_frame(stream), "box")[0] < last_x


def test_dropout_leaves_the_body_out_for_its_duration(
    rig: RigProcess, stream: SimStreamReader
) -> None:
    before = next_frame(stream)  # captured before the dropout began
    assert rig.command("mocap-dropout cf1 0.3") == "ok mocap-dropout cf1 0.3"
    gone = frames_until(stream, lambda f: body(f, "cf1") is None, 1.0, "cf1 to disappear")[-1]
    during = frames_until(stream, lambda f: body(f, "cf1") is not None, 1.0, "cf1 to return")
    missing, back = [gone, *during[:-1]], during[-1]
    # On the server's clock, whatever its speed: the dropout began after `before` was
    # captured and no sooner than `gone`'s capture, and lasts 0.3 s from then.
    start_s, gone_s, end_s = before.capture_time_s, gone.capture_time_s, back.capture_time_s
    assert start_s is not None and gone_s is not None and end_s is not None
    assert end_s - start_s >= 0.3  # back no sooner than 0.3 s after it began
    missing_s = [f.capture_time_s for f in missing]
    assert all(t is not None and t - gone_s < 0.3 for t in missing_s)  # and no later
    assert all(body(f, "cf2") is not None and body(f, "box") is not None for f in during)
    assert rig.state()["mocap"]["counts"]["bodies_dropped"] == len(missing)


def test_occlusion_flags_the_body_until_restored(rig: RigProcess, stream: SimStreamReader) -> None:
    next_frame(stream)
    assert rig.command("mocap-occlude cf2 inf") == "ok mocap-occlude cf2 inf"
    frames_until(stream, lambda f: is_nan(f, "cf2"), 1.0, "cf2 not tracked")
    assert all(is_nan(f, "cf2") and not is_nan(f, "cf1") for f in collect(stream, 10))
    assert rig.command("mocap-restore cf2") == "ok mocap-restore cf2"
    frames_until(stream, lambda f: not is_nan(f, "cf2"), 1.0, "cf2 tracked again")
    np.testing.assert_allclose(position(next_frame(stream), "cf2"), [1.0, 0.0, 0.0])


def test_nan_lasts_exactly_the_requested_frames(rig: RigProcess, stream: SimStreamReader) -> None:
    next_frame(stream)
    assert rig.command("mocap-nan cf2 5") == "ok mocap-nan cf2 5"
    frames_until(stream, lambda f: is_nan(f, "cf2"), 1.0, "a NaN cf2")
    rest = frames_until(stream, lambda f: not is_nan(f, "cf2"), 1.0, "a finite cf2")
    assert len(rest) == 5  # 4 more NaN frames, then the finite one
    assert all(not is_nan(f, "cf1") for f in rest)
    assert rig.state()["mocap"]["counts"]["nan_bodies"] == 5


def test_swap_exchanges_two_names_for_the_requested_frames(
    rig: RigProcess, stream: SimStreamReader
) -> None:
    def swapped(frame: RawFrame) -> bool:
        return bool(np.allclose(position(frame, "cf1"), [1.0, 0.0, 0.0]))

    next_frame(stream)
    assert rig.command("mocap-swap cf1 cf2 10") == "ok mocap-swap cf1 cf2 10"
    first = frames_until(stream, swapped, 1.0, "cf1 reported at cf2's place")[-1]
    np.testing.assert_allclose(position(first, "cf2"), [0.0, 0.0, 0.0])
    rest = frames_until(stream, lambda f: not swapped(f), 1.0, "the names back")
    assert len(rest) == 10  # 9 more swapped frames, then a correct one
    assert rig.state()["mocap"]["counts"]["swapped_frames"] == 10


def test_rename_sends_the_body_under_another_name(rig: RigProcess, stream: SimStreamReader) -> None:
    next_frame(stream)
    assert rig.command("mocap-rename box ghost 3") == "ok mocap-rename box ghost 3"
    renamed = frames_until(stream, lambda f: body(f, "ghost") is not None, 1.0, "ghost")
    rest = frames_until(stream, lambda f: body(f, "box") is not None, 1.0, "box again")
    assert all(body(f, "box") is None for f in [renamed[-1], *rest[:-1]])
    assert len(rest) == 3


def test_noise_spreads_the_position_by_sigma(rig: RigProcess, stream: SimStreamReader) -> None:
    next_frame(stream)
    assert rig.command("mocap-noise cf1 0.05") == "ok mocap-noise cf1 0.05"
    frames_until(stream, lambda f: bool(np.any(position(f, "cf1") != 0.0)), 1.0, "noise")
    samples = np.array([position(f, "cf1") for f in collect(stream, 60)])
    assert float(np.std(samples)) == pytest.approx(0.05, rel=0.2)
    assert float(np.abs(samples.mean(axis=0)).max()) < 0.03  # zero mean
    assert np.all(np.array([position(f, "cf2") for f in collect(stream, 5)]) == [1.0, 0.0, 0.0])
    assert rig.command("mocap-noise cf1 0") == "ok mocap-noise cf1 0"
    frames_until(stream, lambda f: bool(np.all(position(f, "cf1") == 0.0)), 1.0, "no noise")


def test_latency_holds_every_frame_back(rig: RigProcess, stream: SimStreamReader) -> None:
    next_frame(stream)
    assert rig.command("mocap-latency 0.05") == "ok mocap-latency 0.05"
    frames_until(stream, lambda f: (f.latency_s or 0.0) > 0.04, 1.0, "late frames")
    latencies = [f.latency_s for f in collect(stream, 20)]
    assert all(lat is not None and 0.045 <= lat < 0.1 for lat in latencies)
    assert rig.state()["mocap"]["latency_s"] == 0.05


def test_body_latency_rate_and_pause(rig: RigProcess, stream: SimStreamReader) -> None:
    next_frame(stream)
    assert rig.command("mocap-body-latency box 0.2") == "ok mocap-body-latency box 0.2"

    def box_age(frame: RawFrame) -> float:
        found = body(frame, "box")
        assert found is not None and found.capture_time_s is not None
        assert frame.capture_time_s is not None
        return frame.capture_time_s - found.capture_time_s

    # Ages grow frame by frame until the history is 0.2 s long, then stay.
    frames_until(stream, lambda f: box_age(f) > 0.195, 1.0, "a 0.2 s old box sample")
    assert box_age(next_frame(stream)) == pytest.approx(0.2, abs=0.015)
    assert rig.command("mocap-rate 50") == "ok mocap-rate 50"
    next_frame(stream)  # possibly captured before the change
    frames = collect(stream, 10)
    gaps = np.diff([f.capture_time_s for f in frames])
    assert float(np.median(gaps)) == pytest.approx(0.02, abs=0.003)
    assert rig.command("mocap-pause") == "ok mocap-pause"
    while stream.read(0.1) is not None:  # drain what was sent before the pause
        pass
    assert stream.read(0.2) is None
    assert rig.command("mocap-resume") == "ok mocap-resume"
    next_frame(stream)


# ---------------------------------------------------------------------- the Crazyflies


def test_crazyflie_commands_reach_the_vehicles(rig: RigProcess) -> None:
    assert rig.command("cut cf2") == "ok cut cf2"
    assert rig.command("battery cf1 3.7") == "ok battery cf1 3.7"
    cf1, cf2 = rig.state()["crazyflies"]
    assert cf2["link_cut"] and not cf1["link_cut"]
    assert cf1["battery_v"] == pytest.approx(3.7, abs=1e-3)
    assert rig.command("restore cf2") == "ok restore cf2"
    assert rig.command("loss cf1 0.5") == "ok loss cf1 0.5"
    assert rig.command("reboot cf1") == "ok reboot cf1"
    assert not rig.state()["crazyflies"][1]["link_cut"]
    assert rig.command("cut box") == "error unknown vehicle box"  # the obstacle is no vehicle


def test_cflib_connects_to_a_simulated_crazyflie(rig: RigProcess) -> None:
    with CrazyflieBridge("b", rig.uris["cf2"]) as bridge:
        bridge.connect(10.0)
        telemetry = bridge.telemetry()
        assert telemetry.link_ok and telemetry.landed and not telemetry.armed
        assert telemetry.pose is not None
        np.testing.assert_allclose(telemetry.pose.position_enu_m, [1.0, 0.0, 0.0], atol=1e-3)
    counts = rig.state()["crazyflies"][1]["counts"]
    assert counts["packets_in"] > 0 and counts["log_packets"] > 0


# ---------------------------------------------------------------------- in process


def test_obstacle_moves_from_go_at_constant_velocity_on_its_clock() -> None:
    now = [10.0]
    obstacle = MovingObstacle(ObstacleConfig("o", (1.0, 2.0), (0.5, -1.0), 0.7), lambda: now[0])
    now[0] = 20.0
    assert obstacle.state().position_m == (1.0, 2.0, 0.7) and not obstacle.state().moving
    assert obstacle.go()
    now[0] = 22.0
    state = obstacle.state()
    assert state.position_m == pytest.approx((2.0, 0.0, 0.7))
    assert state.velocity_mps == (0.5, -1.0, 0.0) and state.moving
    assert not obstacle.go()  # a second go changes nothing
    now[0] = 23.0
    assert obstacle.state().position_m == pytest.approx((2.5, -1.0, 0.7))


def test_commands_refuse_bad_input() -> None:
    rig = ExperimentRig(
        [CrazyflieConfig(name="a"), CrazyflieConfig(name="b", start_position_m=(1.0, 0.0, 0.0))],
        base_port=0,
    )
    with rig:
        cases = {
            "": "error empty command",
            "fly": "error unknown command 'fly'",
            "obstacle-go": "error obstacle-go: no obstacle",
            "mocap-nan a": "error mocap-nan takes 2 argument(s), got 1",
            "mocap-nan z 2": "error unknown body z",
            "mocap-swap a z 2": "error unknown body z",
            "cut z": "error unknown vehicle z",
        }
        for line, answer in cases.items():
            assert execute_command(rig, line) == (answer, False), line
        for line in (
            "mocap-nan a x",
            "mocap-nan a 0",
            "mocap-dropout a 0",
            "mocap-dropout a nan",
            "mocap-noise a -1",
            "mocap-noise a inf",
            "mocap-swap a a 1",
            "mocap-rate 0",
            "mocap-latency -0.1",
            "loss a 2",
        ):
            answer, quit_now = execute_command(rig, line)
            assert answer.startswith(f"error {line.split()[0]}: ") and not quit_now, line
        answer, _ = execute_command(rig, "state")
        state = json.loads(answer.removeprefix("ok state "))
        assert state["obstacle"] is None and [c["name"] for c in state["crazyflies"]] == ["a", "b"]
        assert state["mocap"]["counts"]["nan_bodies"] == 0  # nothing refused took effect
        assert execute_command(rig, "quit") == ("ok quit", True)


@pytest.mark.parametrize(
    "argv",
    [
        ["--crazyflies", "0"],
        ["--crazyflies", "2", "--positions", "0,0"],
        ["--crazyflies", "2", "--positions", "0,0;1,x"],
        ["--crazyflies", "2", "--names", "a,a"],
        ["--crazyflies", "2", "--names", "a,b c"],
        ["--crazyflies", "1", "--obstacle", "cf1:0,0:1,0"],
        ["--crazyflies", "1", "--obstacle", "box:0,0"],
        ["--crazyflies", "1", "--obstacle", "box:0,0:1,nan"],
        ["--crazyflies", "1", "--mocap-port", "80"],
        ["--crazyflies", "1", "--mocap-rate", "0"],
    ],
)
def test_bad_arguments_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*argv, "--base-port", "0"]) == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_a_taken_mocap_port_exits_1_and_leaves_no_crazyflie_running() -> None:
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        port = taken.getsockname()[1]
        assert main(["--crazyflies", "1", "--base-port", "0", "--mocap-port", str(port)]) == 1
        rig = ExperimentRig([CrazyflieConfig(name="a")], base_port=0, mocap_port=port)
        with pytest.raises(OSError):
            rig.start()
        assert not rig.crazyflies.running and not rig.mocap.running
    finally:
        taken.close()


def test_parse_obstacle_reads_name_start_and_velocity() -> None:
    assert parse_obstacle("wall:1.5,-2:0,0.3", 0.4) == ObstacleConfig(
        "wall", (1.5, -2.0), (0.0, 0.3), 0.4
    )


def test_the_rig_does_not_import_the_station_side() -> None:
    tree = ast.parse((ROOT / "sim" / "experiment.py").read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert not imported & {"bridges", "cflib", "motioncapture", "textual", "mcap", "matplotlib"}
