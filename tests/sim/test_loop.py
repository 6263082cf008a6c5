"""The loop base of the simulators (sim/loop.py, sim/udp.py): calls onto the loop thread,
the physics schedule, and a toy simulator written on the base, stepped by hand on a
clock the test moves (link cut, restore and packet loss)."""

from __future__ import annotations

import random
import select
import socket
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

from groundstation.errors import ConfigError
from sim.loop import MAX_CATCH_UP_STEPS, FixedStep, LoopCalls
from sim.udp import Address, LinkCounts, UdpLink, VehicleServer


class _Err(Exception):
    pass


def _serve(calls: LoopCalls, stop: threading.Event, seen: list[str]) -> None:
    """A loop as the simulators run theirs: select on the wake pipe, then the calls."""
    for _ in range(1000):  # bounded: 1000 wakes or 10 s of quiet
        if stop.is_set():
            break
        readable, _, _ = select.select([calls.fileno()], [], [], 0.01)
        if readable:
            calls.drain_wake()
        calls.run_pending(lambda: seen.append("published"))
    calls.fail_pending()


def test_a_call_runs_on_the_loop_and_its_result_or_error_comes_back() -> None:
    calls = LoopCalls(_Err, "toy")
    stop, seen = threading.Event(), []
    loop = threading.Thread(target=_serve, args=(calls, stop, seen), daemon=True)
    loop.start()
    try:
        ran_on: list[threading.Thread] = []

        def where() -> int:
            ran_on.append(threading.current_thread())
            return 7

        assert calls.call(where, loop=loop, running=True) == 7
        assert ran_on == [loop] and seen == ["published"]  # published before the answer
        with pytest.raises(ZeroDivisionError):
            calls.call(lambda: 1 // 0, loop=loop, running=True)
        with ThreadPoolExecutor(4) as pool:  # many callers at once
            got = list(
                pool.map(lambda i: calls.call(lambda: i * i, loop=loop, running=True), range(20))
            )
        assert got == [i * i for i in range(20)]
    finally:
        stop.set()
        loop.join(5.0)
        calls.close()


def test_a_loop_that_is_not_running_or_does_not_answer_is_an_error() -> None:
    calls = LoopCalls(_Err, "toy")
    cause = RuntimeError("the loop died")
    with pytest.raises(_Err, match="toy is not running") as info:
        calls.call(lambda: 1, loop=None, running=False, cause=cause)
    assert info.value.__cause__ is cause
    with pytest.raises(_Err, match="toy loop did not answer"):
        calls.call(lambda: 1, loop=None, running=True, timeout_s=0.05)  # nobody serves it
    waiting = ThreadPoolExecutor(1).submit(calls.call, lambda: 1, loop=None, running=True)
    for _ in range(100):  # bounded: until the call is queued
        if not calls._calls.empty():
            break
        threading.Event().wait(0.01)
    calls.fail_pending()  # the loop ended: what is queued fails
    with pytest.raises(_Err, match="toy stopped"):
        waiting.result(5.0)
    calls.close()


def test_on_the_loop_itself_a_call_runs_at_once() -> None:
    calls = LoopCalls(_Err, "toy")
    here = threading.current_thread()
    assert calls.call(lambda: "now", loop=here, running=False) == "now"
    calls.close()


# ---------------------------------------------------------------- the physics schedule


def test_fixed_step_catches_up_at_most_ten_steps_and_drops_a_stall() -> None:
    schedule = FixedStep(0.01, start_s=1.0)
    assert schedule.wait_s(0.5) == 0.01  # never waits beyond one step
    assert schedule.wait_s(0.995) == pytest.approx(0.005)
    assert schedule.due(0.999) == 0
    assert schedule.due(1.0) == 1 and schedule.wait_s(1.0) == pytest.approx(0.01)
    assert schedule.due(1.0301) == 3  # 1.01, 1.02, 1.03
    assert schedule.due(1.0901) == 6  # late, but within the drop bound: caught up
    assert schedule.due(1.35) == MAX_CATCH_UP_STEPS  # 1.10 ... 1.19, still 0.15 s behind:
    assert schedule.wait_s(1.35) == 0.0 and schedule.due(1.35) == 1  # time dropped, a new grid
    assert schedule.due(1.35) == 0 and schedule.wait_s(1.35) == pytest.approx(0.01)


# ---------------------------------------------------------------- a simulator on the base


class ManualClock:
    """A clock a test steps itself (s)."""

    def __init__(self, now_s: float = 100.0) -> None:
        self.now_s = now_s

    def __call__(self) -> float:
        return self.now_s


class EchoVehicle:
    """The least a VehicleServer flies: counts its steps, echoes what it hears."""

    def __init__(self) -> None:
        self.steps = 0
        self.outbox: list[bytes] = []

    def step(self, dt_s: float) -> None:
        self.steps += 1
        self.outbox.append(b"step %d" % self.steps)

    def pop_outgoing(self) -> list[bytes]:
        out, self.outbox = self.outbox, []
        return out


class EchoServer(VehicleServer[str, EchoVehicle]):
    """A new simulator written on the base: a vehicle builder and a delivery, no more."""

    def __init__(self, names: list[str], clock: ManualClock, seed: int = 0) -> None:
        super().__init__(
            names,
            key_name="name",
            base_port=0,
            physics_rate_hz=100.0,
            max_datagram_bytes=2048,
            seed=seed,
            error=_Err,
            name="echo",
            thread_name="sim-echo",
            clock=clock,
        )

    def vehicle(self, name: str) -> EchoVehicle:
        return self._link(name).vehicle

    def counts(self, name: str) -> LinkCounts:
        return self._call(self._link(name).counts)

    def port(self, name: str) -> int:
        return self._link(name).port

    def _new_vehicle(self, index: int) -> EchoVehicle:
        return EchoVehicle()

    def _deliver(self, link: UdpLink[EchoVehicle], data: bytes, sender: Address) -> None:
        link.peer = sender
        link.vehicle.outbox.append(b"echo " + data)


class Peer:
    """A client socket of the echo server."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.server = ("127.0.0.1", port)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.server)

    def take(self, count: int) -> list[bytes]:
        """The next ``count`` datagrams (waits for each, at most 2 s)."""
        self.sock.settimeout(2.0)
        return [self.sock.recv(2048) for _ in range(count)]

    def quiet(self) -> bool:
        """Whether nothing more is waiting (after a short grace for delivery)."""
        self.sock.settimeout(0.05)
        try:
            self.sock.recv(2048)
        except TimeoutError:
            return True
        return False


def _turn_until_heard(server: EchoServer, name: str, datagrams: int) -> None:
    """Turn the loop (no time passes) until the link has read ``datagrams`` in all."""
    for _ in range(100):  # bounded: each turn waits up to 0.1 s for a datagram
        if server.counts(name).datagrams_in >= datagrams:
            return
        server.run_once(0.1)
    pytest.fail(f"{name} did not read {datagrams} datagrams")


def test_a_vehicle_server_by_hand_steps_on_its_clock_and_cuts_and_loses_on_demand() -> None:
    clock = ManualClock()
    server = EchoServer(["a", "b"], clock)
    with pytest.raises(ConfigError, match="no vehicle 'z'") as info:
        server.cut("z")
    assert info.value.key == "name"
    server.open()
    peer = Peer(server.port("a"))
    try:
        with pytest.raises(_Err, match="echo already started"):
            server.start()
        peer.send(b"hello")
        _turn_until_heard(server, "a", 1)
        assert peer.take(2) == [b"echo hello", b"step 1"]  # answered, then the first step
        clock.now_s += 0.0301
        server.run_once()  # the steps at t0 + 0.01, 0.02, 0.03
        assert server.vehicle("a").steps == server.vehicle("b").steps == 4
        assert peer.take(3) == [b"step 2", b"step 3", b"step 4"]
        assert server.vehicle("b").outbox == []  # b has no peer: nothing to send it to

        server.cut("a")  # by hand the owning thread's calls run at once
        peer.send(b"lost")
        _turn_until_heard(server, "a", 2)
        clock.now_s += 0.01
        server.run_once()
        assert peer.quiet()
        cut = server.counts("a")
        assert cut.dropped_while_cut == 2 and cut.datagrams_out == 5  # one in, one step out
        server.restore("a")

        server.set_packet_loss("a", 1.0)
        clock.now_s += 0.01
        server.run_once()
        assert peer.quiet() and server.counts("a").dropped_by_loss == 1
        server.set_packet_loss("a", 0.0)
        clock.now_s += 0.01
        server.run_once()
        assert peer.take(1) == [b"step 7"]
        with pytest.raises(ConfigError, match="must be in"):
            server.set_packet_loss("a", 1.5)
    finally:
        peer.sock.close()
        server.stop()
    assert not server.running
    with pytest.raises(_Err, match="echo stopped"):
        server.run_once()


def test_packet_loss_drops_the_asked_fraction_with_a_seeded_draw() -> None:
    def lost(seed: int) -> int:
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        link = UdpLink(EchoVehicle(), sender, rng=random.Random(seed))
        link.peer = ("127.0.0.1", 9)  # the discard port: nobody needs to listen
        link.loss = 0.25
        try:
            link.send([b"x"] * 2000)
            return link.counts().dropped_by_loss
        finally:
            link.close()

    assert lost(3) == lost(3)  # the same draws for the same seed
    assert 400 <= lost(3) <= 600  # 2000 x 0.25 = 500, sigma 19


def test_a_loop_that_dies_keeps_its_error_and_fails_the_calls_waiting() -> None:
    class Dies(EchoServer):
        def _tick(self, now_s: float) -> None:
            raise RuntimeError("boom")

    server = Dies(["a"], ManualClock())
    server.start()
    try:
        server._thread.join(5.0)  # type: ignore[union-attr]
        assert not server.running
        assert isinstance(server.error, RuntimeError)
        with pytest.raises(_Err, match="echo is not running") as info:
            server.cut("a")
        assert info.value.__cause__ is server.error
    finally:
        server.stop()
