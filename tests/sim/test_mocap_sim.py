"""The simulated mocap: its wire format (checked against the independent decoder in
bridges.mocap), its fault injection (frame by frame, no clock) and its UDP server."""

from __future__ import annotations

import ast
import json
import math
import socket
import struct
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

import sim.mocap as mocap_module
from bridges.mocap import RawFrame, RigidTransform, decode_flmc, yaw_of
from groundstation.errors import ConfigError
from sim.crazyflie import CrazyflieConfig, CrazyflieSimServer
from sim.mocap import (
    CONTROL,
    HEADER,
    BodySample,
    MocapFrameBuilder,
    SimMocapServer,
    crazyflie_source,
    encode_frame,
    yaw_sample,
)

ROOT = Path(__file__).resolve().parents[2]
DT = 0.01


def decode(datagram: bytes, at: float = 0.0) -> RawFrame:
    return decode_flmc(datagram, at, offset_s=0.0)


def names(frame: RawFrame) -> list[str]:
    return [b.name for b in frame.bodies]


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)  # polling interval of a condition with a deadline


@pytest.mark.parametrize("path", ["sim/crazyflie.py", "sim/mocap.py"])
def test_sim_modules_do_not_import_bridges(path: str) -> None:
    tree = ast.parse((ROOT / path).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert not imported & {"bridges", "cflib", "motioncapture", "textual", "mcap", "matplotlib"}


def test_encoded_frames_decode_to_the_same_numbers() -> None:
    data = encode_frame(
        7,
        10.0,
        10.004,
        [
            ("cf1", 10.0, (1.0, -2.0, 0.5), (1.0, 0.0, 0.0, 0.0), 0),
            ("drône-2", 9.98, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 1),
        ],
    )
    frame = decode_flmc(data, 10.01, offset_s=0.0)
    assert frame.frame_number == 7 and names(frame) == ["cf1", "drône-2"]
    assert frame.capture_time_s == 10.0 and frame.latency_s == pytest.approx(0.01)
    np.testing.assert_allclose(frame.bodies[0].position_m, [1.0, -2.0, 0.5])
    assert frame.bodies[1].capture_time_s == pytest.approx(9.98)
    assert np.all(np.isnan(frame.bodies[1].position_m))  # flagged not tracked
    # Unknown clock offset: station time = server time + (receive - send).
    shifted = decode_flmc(data, 110.01, offset_s=None)
    assert shifted.capture_time_s == pytest.approx(110.006)
    assert shifted.latency_s == pytest.approx(0.004)


@pytest.mark.parametrize(
    "mangle",
    [
        lambda d: d[:-1],
        lambda d: d + b"\0",
        lambda d: b"XXXX" + d[4:],
        lambda d: d[:4] + struct.pack("<H", 2) + d[6:],
        lambda d: d[:10],
    ],
)
def test_malformed_datagrams_are_refused(mangle: Callable[[bytes], bytes]) -> None:
    data = encode_frame(0, 0.0, 0.0, [("a", 0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0)])
    with pytest.raises(ValueError):
        decode(mangle(data))


def test_names_must_fit() -> None:
    with pytest.raises(ValueError):
        encode_frame(0, 0.0, 0.0, [("x" * 65, 0.0, (0, 0, 0), (1, 0, 0, 0), 0)])


def test_the_mocap_frame_is_the_world_through_the_configured_transform() -> None:
    rotation = RigidTransform.from_yaw(0.7).rotation
    builder = MocapFrameBuilder(
        mocap_from_world_rotation=rotation, mocap_from_world_translation_m=(1.0, 2.0, 3.0)
    )
    frame = decode(builder.build(0.0, {"a": yaw_sample((0.5, -0.5, 1.0), 0.2)}))
    body = frame.bodies[0]
    world_from_mocap = RigidTransform(rotation, np.array([1.0, 2.0, 3.0])).inverse()
    np.testing.assert_allclose(world_from_mocap.apply_point(body.position_m), [0.5, -0.5, 1.0])
    assert body.quaternion_wxyz is not None
    assert yaw_of(body.quaternion_wxyz) == pytest.approx(0.9)  # 0.7 + 0.2
    assert yaw_of(world_from_mocap.apply_quaternion(body.quaternion_wxyz)) == pytest.approx(0.2)


def test_builder_rejects_a_reflection() -> None:
    with pytest.raises(ConfigError):
        MocapFrameBuilder(mocap_from_world_rotation=np.diag([1.0, 1.0, -1.0]))


def test_noise_has_the_requested_spread() -> None:
    builder = MocapFrameBuilder(seed=3)
    builder.set_noise("a", 0.01)
    samples = np.array(
        [
            decode(builder.build(k * DT, {"a": BodySample((1.0, 2.0, 3.0))})).bodies[0].position_m
            for k in range(2000)
        ]
    )
    np.testing.assert_allclose(samples.mean(axis=0), [1.0, 2.0, 3.0], atol=0.001)
    np.testing.assert_allclose(samples.std(axis=0), 0.01, rtol=0.1)


def test_body_latency_reports_an_older_sample_with_its_own_time() -> None:
    builder = MocapFrameBuilder()
    builder.set_body_latency("a", 0.05)
    frame = None
    for k in range(20):
        t = k * DT
        frame = decode(
            builder.build(t, {"a": BodySample((t, 0.0, 0.0)), "b": BodySample((t, 1.0, 0.0))})
        )
    assert frame is not None
    a, b = frame.bodies
    t_last = 19 * DT
    assert a.capture_time_s == pytest.approx(t_last - 0.05)
    assert a.position_m[0] == pytest.approx(t_last - 0.05)
    assert b.capture_time_s == pytest.approx(t_last) and b.position_m[0] == pytest.approx(t_last)


def test_dropouts_nan_frames_swaps_and_renames_last_as_asked() -> None:
    builder = MocapFrameBuilder()
    scene = {
        "a": BodySample((0.0, 0.0, 0.0)),
        "b": BodySample((1.0, 0.0, 0.0)),
        "c": BodySample((2.0, 0.0, 0.0)),
    }
    builder.dropout("a", until_s=0.02)
    builder.dropout("b", until_s=0.01, flagged=True)
    builder.nan_frames("c", 2)
    frames = [decode(builder.build(k * DT, scene)) for k in range(4)]
    assert [names(f) for f in frames] == [["b", "c"], ["b", "c"], ["a", "b", "c"], ["a", "b", "c"]]
    assert np.all(np.isnan(frames[0].bodies[0].position_m))  # b flagged not tracked
    nan_c = [bool(np.all(np.isnan(f.bodies[-1].position_m))) for f in frames]
    assert nan_c == [True, True, False, False]
    builder.swap_names("a", "b", 2)
    builder.rename("c", "intruder", 1)
    frames = [decode(builder.build(1.0 + k * DT, scene)) for k in range(3)]
    assert [names(f) for f in frames] == [["b", "a", "intruder"], ["b", "a", "c"], ["a", "b", "c"]]
    np.testing.assert_allclose(frames[0].bodies[0].position_m, [0.0, 0.0, 0.0])  # a's, named b
    counts = builder.counts
    assert counts["bodies_dropped"] == 2 and counts["nan_bodies"] == 2
    assert counts["swapped_frames"] == 2 and counts["renamed_bodies"] == 1
    with pytest.raises(ConfigError):
        builder.swap_names("a", "a", 1)
    with pytest.raises(ConfigError):
        builder.nan_frames("a", 0)


class ManualClock:
    """The server's clock, stepped by the test (s)."""

    def __init__(self, now_s: float = 100.0) -> None:
        self.now_s = now_s

    def __call__(self) -> float:
        return self.now_s


class Client:
    """A bare FLMC subscriber (or fixed destination) of a server stepped by hand."""

    def __init__(self, server: tuple[str, int], sock: socket.socket | None = None) -> None:
        self.server = server
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
        self.sock = sock

    def send(self, magic: bytes) -> None:
        self.sock.sendto(CONTROL.pack(magic, 1, 0), self.server)

    def take(self) -> list[RawFrame]:
        """Every frame sent so far (the server sent them before this is called; loopback
        delivery gets a short grace), with the server-side latency (send - capture)."""
        out = []
        self.sock.settimeout(0.05)
        while True:
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                return out
            send_s = HEADER.unpack_from(data)[5]  # received as sent: server-side latency
            out.append(decode_flmc(data, send_s, offset_s=0.0))

    def close(self) -> None:
        self.sock.close()


def run_for(server: SimMocapServer, clock: ManualClock, duration_s: float, dt_s: float) -> None:
    """Turn the server's loop by hand through ``duration_s`` of its time, ``dt_s`` a turn."""
    for _ in range(round(duration_s / dt_s)):
        clock.now_s += dt_s
        server.run_once()


def request(server: SimMocapServer, client: Client, magic: bytes = b"FLMS") -> None:
    """Send a request and turn the loop (no time passes) until the server has read it."""

    def seen() -> tuple[int, int, int]:
        state = server.state()
        return state.counts.subscriptions, state.counts.malformed_requests, len(state.subscribers)

    before = seen()
    client.send(magic)
    for _ in range(100):  # bounded: each turn waits up to 0.1 s for the datagram
        server.run_once(0.1)
        if seen() != before:
            return
    pytest.fail(f"the server did not read {magic!r}")


def test_server_streams_to_subscribers_at_its_rate(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mocap_module, "SUBSCRIPTION_TIMEOUT_S", 0.3)
    clock = ManualClock()
    server = SimMocapServer(lambda: {"a": BodySample((0.0, 0.0, 1.0))}, rate_hz=100.0, clock=clock)
    server.open()
    client = Client(server.address)
    try:
        run_for(server, clock, 0.1, 0.01)
        assert client.take() == []  # nothing before subscribing
        assert server.state().counts.frames_built == 10  # at t0 + 0.01, ..., t0 + 0.1
        request(server, client)
        subscribed_s = clock.now_s
        run_for(server, clock, 0.25, 0.01)
        frames = client.take()
        assert len(frames) == 25  # one a period
        numbers = [f.frame_number for f in frames]
        assert numbers == list(range(10, 35))  # no gaps
        gaps = np.diff([f.capture_time_s for f in frames])
        np.testing.assert_allclose(gaps, 0.01, atol=1e-9)
        assert all(f.latency_s == 0.0 for f in frames)  # sent as captured
        request(server, client, b"XXXX")
        assert server.state().counts.malformed_requests == 1
        run_for(server, clock, 0.1, 0.01)  # not renewed: the subscription lapses after 0.3 s
        last = client.take()[-1]
        assert last.capture_time_s is not None
        assert 0.29 < last.capture_time_s - subscribed_s <= 0.3 + 1e-9
        assert server.state().subscribers == ()
        run_for(server, clock, 0.2, 0.01)
        assert client.take() == []
        request(server, client)
        run_for(server, clock, 0.05, 0.01)
        assert len(client.take()) == 5
        request(server, client, b"FLMU")
        run_for(server, clock, 0.05, 0.01)
        assert client.take() == [] and server.state().subscribers == ()
    finally:
        client.close()
        server.stop()


def test_server_latency_rate_and_pause_on_demand() -> None:
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    clock = ManualClock()
    server = SimMocapServer(
        lambda: {"a": BodySample((0.0, 0.0, 1.0))},
        rate_hz=100.0,
        destinations=[receiver.getsockname()],
        clock=clock,
    )
    server.open()
    client = Client(server.address, receiver)
    try:
        run_for(server, clock, 0.05, 0.01)
        assert len(client.take()) == 5  # a fixed destination needs no subscription
        server.set_latency(0.04)
        run_for(server, clock, 0.3, 0.001)
        frames = client.take()
        assert len(frames) == 26  # 30 captured, the last 4 still held back
        assert all(f.latency_s == pytest.approx(0.04, abs=0.0011) for f in frames)
        server.set_latency(0.0)
        server.set_rate(20.0)
        run_for(server, clock, 0.1, 0.001)  # what was held back, then the new grid
        client.take()
        run_for(server, clock, 0.5, 0.001)
        frames = client.take()
        assert len(frames) == 10
        gaps = np.diff([f.capture_time_s for f in frames])
        np.testing.assert_allclose(gaps, 0.05, atol=0.0011)
        server.pause()
        run_for(server, clock, 0.2, 0.001)
        assert client.take() == []
        state = server.state()
        assert state.paused and state.rate_hz == 20.0 and state.subscribers[0].fixed
        with pytest.raises(ConfigError):
            server.set_rate(0.0)
    finally:
        client.close()
        server.stop()


def test_server_calls_from_another_thread_wait_for_the_next_turn() -> None:
    clock = ManualClock()
    server = SimMocapServer(lambda: {"a": BodySample((0.0, 0.0, 1.0))}, clock=clock)
    server.open()
    try:
        with ThreadPoolExecutor(1) as pool:
            paused = pool.submit(server.pause)
            for _ in range(100):  # bounded: until the call has been run on a turn
                server.run_once(0.1)
                if paused.done():
                    break
            paused.result(5.0)
        assert server.state().paused
    finally:
        server.stop()


def test_crazyflie_source_follows_the_simulated_vehicles() -> None:
    fleet = CrazyflieSimServer(
        [
            CrazyflieConfig(name="cf1", start_position_m=(0.5, 1.0, 0.0), start_yaw_rad=0.3),
            CrazyflieConfig(name="cf2", start_position_m=(-1.0, 0.0, 0.0)),
        ],
        base_port=0,
    )
    fleet.start()
    try:
        samples = crazyflie_source(fleet)()
        assert set(samples) == {"cf1", "cf2"}
        assert samples["cf1"].position_m == pytest.approx((0.5, 1.0, 0.0))
        w, _, _, z = samples["cf1"].quaternion_wxyz
        assert 2.0 * math.atan2(z, w) == pytest.approx(0.3)
    finally:
        fleet.stop()


def test_stdin_commands_drive_the_faults() -> None:
    from sim.mocap import circle_scene, execute_command

    server = SimMocapServer(circle_scene(3), rate_hz=100.0)
    server.start()
    try:
        assert execute_command(server, "rate 50") == ("ok rate 50", False)
        assert execute_command(server, "nan cf1 2")[0] == "ok nan cf1 2"
        assert execute_command(server, "swap cf1 cf1 1")[0].startswith("error swap:")
        assert execute_command(server, "dropout cf2 x")[0].startswith("error dropout:")
        assert execute_command(server, "fly")[0] == "error unknown command 'fly'"
        answer, quit_now = execute_command(server, "state")
        state = json.loads(answer.removeprefix("ok state "))
        assert state["rate_hz"] == 50.0 and not quit_now
        assert execute_command(server, "quit") == ("ok quit", True)
    finally:
        server.stop()
