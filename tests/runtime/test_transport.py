"""Mailboxes wait for deadlines on the clock they are given: real time, or simulated time
that moves only when every participant waits."""

from __future__ import annotations

import threading
import time

from groundstation.runtime.transport import Mailbox, SimulatedClock, WallClock, as_clock


def test_a_plain_callable_waits_in_real_time_and_a_clock_its_own_way() -> None:
    assert isinstance(as_clock(time.monotonic), WallClock)
    clock = SimulatedClock(1)
    assert as_clock(clock) is clock


def test_a_message_already_there_is_taken_after_the_deadline() -> None:
    for clock in (time.monotonic, SimulatedClock(1, start_s=10.0)):
        box = Mailbox(clock)
        box.put("late")
        assert box.get(clock() - 1.0) == "late"
        assert box.get(clock() - 1.0) is None


def test_a_lone_waiter_jumps_to_its_deadline() -> None:
    clock = SimulatedClock(1)
    box = Mailbox(clock)
    assert box.get(5.0) is None
    assert clock() == 5.0 and clock.jumps == 1


def test_time_stands_still_while_a_participant_runs() -> None:
    clock = SimulatedClock(2)  # the waiter and this thread
    box = Mailbox(clock)
    got: list[object] = []
    done = threading.Event()

    def wait() -> None:
        got.append(box.get(1.0))
        done.set()

    waiter = threading.Thread(target=wait)
    waiter.start()
    assert not done.wait(0.2)  # this thread runs: the waiter's deadline does not come
    box.put("message")
    assert done.wait(30.0)
    waiter.join(30.0)
    assert got == ["message"] and clock() == 0.0 and clock.jumps == 0


def test_sleepers_wake_in_order_of_their_deadlines() -> None:
    clock = SimulatedClock(3)
    woke: list[tuple[str, float]] = []

    def sleeper(name: str, duration_s: float) -> None:
        clock.sleep(duration_s)
        woke.append((name, clock()))
        clock.leave()

    threads = [threading.Thread(target=sleeper, args=a) for a in (("b", 2.0), ("a", 1.0))]
    for t in threads:
        t.start()
    box = Mailbox(clock)
    assert box.get(3.0) is None  # the third participant
    for t in threads:
        t.join(30.0)
    assert woke == [("a", 1.0), ("b", 2.0)] and clock() == 3.0 and clock.jumps == 3
