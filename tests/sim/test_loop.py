"""Calls onto a simulator's loop thread (sim/loop.py), shared by the three simulators."""

from __future__ import annotations

import select
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

from sim.loop import LoopCalls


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
