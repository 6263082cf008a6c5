"""The I/O-thread base of the links (bridges/iothread.py), on the station clock.

The pure pieces (the send grid, the setpoint stream, the command queue) are stepped by
hand; the thread itself through a minimal link kind, :class:`EchoLink`, whose clock the
test sets: what it checks is the order of events (an answer after the publish that shows
its effect, every request failed when the thread ends), never how long anything takes.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import pytest

from bridges.base import BridgeError, CommandTimeout, Setpoint
from bridges.iothread import (
    ActiveCommand,
    Answered,
    CommandQueue,
    IoThread,
    SetpointStream,
    StopStream,
    StreamSetpoint,
    next_on_grid,
)
from tests.bridges.clock import ManualClock

# ---- the pure pieces ------------------------------------------------------------------


def test_next_on_grid_keeps_a_steady_grid_and_restarts_after_falling_behind() -> None:
    assert next_on_grid(10.0, 0.25, 10.1) == 10.25  # late within a period: same grid
    assert next_on_grid(10.0, 0.25, 10.25) == 10.5  # a whole period late: from now
    assert next_on_grid(10.0, 0.25, 12.0) == 12.25
    assert next_on_grid(-math.inf, 0.25, 3.0) == 3.25  # the first send


def test_setpoint_stream_sends_at_once_then_on_its_grid() -> None:
    stream: SetpointStream[str] = SetpointStream(0.25)
    assert stream.due(0.0) is None and stream.since_s is None
    stream.update("a", 1.0)
    assert stream.since_s == 1.0 and stream.due(1.0) == "a"  # a new stream: at once
    stream.advance(1.0)
    assert stream.due(1.125) is None and stream.due(1.25) == "a"
    stream.advance(1.25)
    stream.update("b", 1.375)  # half a period after the last send: at once
    assert stream.due(1.375) == "b"
    stream.advance(1.375)
    stream.update("c", 1.4375)  # less than half a period after: waits for the grid
    assert stream.due(1.4375) is None and stream.due(1.625) == "c"
    stream.advance(1.625, sent=False)  # a send that failed is not counted
    assert (stream.sent, stream.max_gap_s, stream.next_s) == (3, 0.25, 1.875)
    assert stream.stop() and not stream.stop()
    assert stream.due(10.0) is None and stream.since_s is None
    assert stream.sent == 3  # the count spans every stream of the link


@dataclass(frozen=True, slots=True)
class Job(Answered[None]):
    name: str


def test_command_queue_runs_commands_one_at_a_time_in_order() -> None:
    answers: list[tuple[Future[Any], Any, BridgeError | None]] = []
    commands: CommandQueue[Job, ActiveCommand[Job]] = CommandQueue(
        ActiveCommand, lambda f, v, e: answers.append((f, v, e))
    )
    first, cancelled, third = (
        Job(name, deadline_s=1.0) for name in ("first", "cancelled", "third")
    )
    for job in (first, cancelled, third):
        commands.submit(job)
    active = commands.current()
    assert active is not None and active.request is first and active.sends == 0
    assert commands.current() is active  # one at a time
    assert first.result.running()
    commands.finish(active, None)
    assert answers == [(first.result, None, None)] and not first.result.done()  # not yet
    assert cancelled.result.cancel()
    nxt = commands.current()
    assert nxt is not None and nxt.request is third  # the cancelled one is skipped
    error = BridgeError("v", "link lost")
    commands.submit(Job("fourth", deadline_s=1.0))
    commands.fail(error)
    assert commands.active is None and commands.current() is None
    assert [e for _, _, e in answers[1:]] == [error, error]


# ---- the thread, through a minimal kind ----------------------------------------------------


@dataclass(frozen=True, slots=True)
class Echo(Answered[str]):
    """Answered with ``text`` by the next cycle."""

    text: str


@dataclass(frozen=True, slots=True)
class Hold(Answered[None]):
    """Never answered until the thread ends (a command that waits for the vehicle)."""


@dataclass(frozen=True, slots=True)
class EchoSnapshot:
    echoed: tuple[str, ...]
    streaming: bool
    time_s: float
    alive: bool


class EchoLink(IoThread[EchoSnapshot, Echo | Hold | StreamSetpoint | StopStream]):
    """The least a link kind implements: apply, service, next wake-up, snapshot, fail."""

    def __init__(self, clock: ManualClock) -> None:
        super().__init__("e1", thread_name="echo-e1", clock=clock)
        self._echoed: list[str] = []
        self._waiting: list[Echo] = []
        self._commands: CommandQueue[Hold, ActiveCommand[Hold]] = CommandQueue(
            ActiveCommand, self._answer
        )
        self._stream: SetpointStream[Setpoint] = SetpointStream(0.25)
        self.snapshot = self._build_snapshot(clock(), alive=True)

    def _apply(self, item: Echo | Hold | StreamSetpoint | StopStream, now: float) -> None:
        if isinstance(item, Echo):
            self._waiting.append(item)
        elif isinstance(item, Hold):
            self._commands.submit(item)
        elif isinstance(item, StreamSetpoint):
            self._stream.update(item.setpoint, now)
        else:
            self._stream.stop()

    def _service(self, now: float) -> None:
        self._commands.current()
        for echo in self._waiting:
            self._echoed.append(echo.text)
            self._answer(echo.result, echo.text, None)
        self._waiting = []

    def _next_wakeup(self, now: float) -> float:
        return self._stream.next_s

    def _build_snapshot(self, now: float, *, alive: bool) -> EchoSnapshot:
        return EchoSnapshot(tuple(self._echoed), self._stream.since_s is not None, now, alive)

    def _fail_work(self, error: BridgeError) -> None:
        self._commands.fail(error)


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture
def link(clock: ManualClock) -> Iterator[EchoLink]:
    link = EchoLink(clock)
    link.start()
    yield link
    link.stop(5.0)


def test_an_answer_comes_after_the_snapshot_that_shows_it(link: EchoLink) -> None:
    seen: list[tuple[str, ...]] = []

    def answered_after_publish() -> None:
        seen.append(link.snapshot.echoed)

    request = Echo("hello", deadline_s=1001.0)
    request.result.add_done_callback(lambda _: answered_after_publish())
    assert link.ask(request, "echo") == "hello"
    assert seen == [("hello",)]


def test_wait_for_ends_at_its_deadline_on_the_station_clock(
    link: EchoLink, clock: ManualClock
) -> None:
    link.post(StreamSetpoint(Setpoint.hover()))
    assert link.wait_for(lambda s: s.streaming, math.inf)
    clock.advance(10.0)
    assert not link.wait_for(lambda s: not s.streaming, clock() - 1.0)  # already past
    link.post(StopStream())
    assert link.wait_for(lambda s: not s.streaming and s.time_s >= 1010.0, math.inf)


def test_everything_waiting_fails_when_the_thread_stops(clock: ManualClock) -> None:
    link = EchoLink(clock)
    link.start()
    held = Hold(deadline_s=math.inf)
    queued = Hold(deadline_s=math.inf)
    link.post(held)
    link.post(queued)
    assert link.wait_for(lambda s: held.result.running(), math.inf)
    link.stop(5.0)
    for request in (held, queued):
        with pytest.raises(BridgeError, match="link is closed"):
            request.result.result(timeout=5.0)
    assert not link.snapshot.alive and not link.alive
    with pytest.raises(BridgeError, match="link is closed"):
        link.post(Echo("late", deadline_s=math.inf))


def test_a_thread_that_dies_fails_its_requests_with_the_cause(clock: ManualClock) -> None:
    class Exploding(EchoLink):
        def _service(self, now: float) -> None:
            super()._service(now)
            if now > 1000.0:
                raise RuntimeError("boom")

    link = Exploding(clock)
    link.start()
    try:
        held = Hold(deadline_s=math.inf)
        link.post(held)
        assert link.wait_for(lambda s: held.result.running(), math.inf)
        clock.advance(1.0)
        with pytest.raises(BridgeError, match="I/O thread failed: RuntimeError"):
            held.result.result(timeout=5.0)
        assert isinstance(link.fatal_error, RuntimeError)
        assert link.wait_for(lambda s: not s.alive, math.inf)
    finally:
        link.stop(5.0)


def test_ask_gives_up_on_a_thread_that_does_not_answer(clock: ManualClock) -> None:
    link = EchoLink(clock)
    link.start()
    try:
        # A deadline long past: the caller waits only the margin for the thread.
        with pytest.raises(CommandTimeout, match="hold: the I/O thread did not answer"):
            link.ask(Hold(deadline_s=0.0), "hold")
    finally:
        link.stop(5.0)
