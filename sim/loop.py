"""A simulator's loop thread: what the simulated fleet, the simulated Crazyflies and the
simulated mocap stream share.

Each simulator owns its state on one loop thread. :class:`SimLoop` is that thread: it
starts and stops it, keeps the exception that ended it, and turns its loop (wait in
``select`` for a socket or a call, read what came, run the calls, then the simulator's
timed work at the clock's now). A simulator names its sockets and its timed work; the
rest is written once here. A test may instead :meth:`~SimLoop.open` it without a thread
and turn the loop by hand (:meth:`~SimLoop.run_once`) on a clock it steps itself.

Other threads (the fault-injection commands, a test) act on a simulator only through
:meth:`LoopCalls.call`, which queues the function for the loop, wakes it through a
socket pair that its ``select`` watches, and waits for the answer. The loop runs what is
queued with :meth:`LoopCalls.run_pending` and, when it ends, fails what is left with
:meth:`LoopCalls.fail_pending`. :class:`FixedStep` is the schedule of a physics step of
fixed length on that clock.
"""

from __future__ import annotations

import abc
import contextlib
import queue
import select
import socket
import sys
import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from typing import Any, Self, TypeVar

__all__ = ["MAX_CATCH_UP_STEPS", "FixedStep", "LoopCalls", "SimLoop"]

MAX_CATCH_UP_STEPS = 10
"""The most physics steps one turn of a loop runs to catch up with its clock."""
DROP_BEHIND_S = 0.1
"""A loop further behind its clock than this drops the time instead of bursting."""

_T = TypeVar("_T")


class LoopCalls:
    """The queue of calls onto one loop thread, and the pipe that wakes it.

    Args:
        error: The simulator's error type, raised to a caller when the loop is not
            running or does not answer.
        name: What the messages call the loop (``"fleet"``, ``"mocap server"``).
    """

    def __init__(self, error: type[Exception], name: str) -> None:
        self._error = error
        self._name = name
        self._calls: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = queue.SimpleQueue()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)

    def fileno(self) -> int:
        """The descriptor the loop's ``select`` watches: readable when woken."""
        return self._wake_r.fileno()

    def wake(self) -> None:
        """Wake the loop (any thread; never blocks)."""
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    def drain_wake(self) -> None:
        """Empty the wake pipe (loop thread, once ``select`` saw it readable)."""
        with contextlib.suppress(BlockingIOError, OSError):
            while self._wake_r.recv(4096):
                pass

    def call(
        self,
        fn: Callable[[], _T],
        *,
        loop: threading.Thread | None,
        running: bool,
        cause: BaseException | None = None,
        timeout_s: float = 5.0,
    ) -> _T:
        """Run ``fn`` on the loop thread and return its result (its exception raised).

        Args:
            fn: What to run.
            loop: The loop thread (``fn`` runs at once when called from it).
            running: Whether the loop runs now.
            cause: Why it stopped, if it died (chained to the error).
            timeout_s: How long to wait for the answer.

        Raises:
            The simulator's error: the loop is not running or does not answer in time.
        """
        if threading.current_thread() is loop:
            return fn()
        if not running:
            raise self._error(f"{self._name} is not running") from cause
        future: Future[_T] = Future()
        self._calls.put((fn, future))
        self.wake()
        try:
            return future.result(timeout=timeout_s)
        except TimeoutError as e:
            raise self._error(f"{self._name} loop did not answer") from e

    def run_pending(self, before_answering: Callable[[], None] | None = None) -> bool:
        """Run every queued call (loop thread); returns whether there was one.

        ``before_answering`` runs after the calls and before their callers hear back
        (a simulator that publishes its state, so that a caller sees its change).
        """
        done: list[tuple[Future[Any], Any, Exception | None]] = []
        while True:
            try:
                fn, future = self._calls.get_nowait()
            except queue.Empty:
                break
            if not future.set_running_or_notify_cancel():
                continue
            try:
                done.append((future, fn(), None))
            except Exception as e:  # handed to the caller, who re-raises it
                done.append((future, None, e))
        if not done:
            return False
        if before_answering is not None:
            before_answering()
        for future, result, error in done:
            if error is None:
                future.set_result(result)
            else:
                future.set_exception(error)
        return True

    def fail_pending(self) -> None:
        """Fail every call still queued (the loop has ended)."""
        while True:
            try:
                _, future = self._calls.get_nowait()
            except queue.Empty:
                return
            future.set_exception(self._error(f"{self._name} stopped"))

    def close(self) -> None:
        """Close the wake pipe."""
        self._wake_r.close()
        self._wake_w.close()


class FixedStep:
    """The schedule of a physics step of fixed length ``dt_s`` on a clock (seconds).

    Steps fall on the grid t0 + k dt. A loop asks how long it may wait for the next one
    (:meth:`wait_s`) and, when it wakes, how many are due (:meth:`due`): at most
    :data:`MAX_CATCH_UP_STEPS` at once, and a loop left more than
    :data:`DROP_BEHIND_S` behind (a stalled machine) drops that time instead of
    bursting through it. Pure: it reads no clock.

    Args:
        dt_s: Step length, s (positive).
        start_s: Time of the first step, s.
    """

    def __init__(self, dt_s: float, start_s: float) -> None:
        self.dt_s = dt_s
        self._next_s = start_s

    def wait_s(self, now_s: float) -> float:
        """How long a loop may wait at ``now_s`` (never beyond one step)."""
        return min(max(0.0, self._next_s - now_s), self.dt_s)

    def due(self, now_s: float) -> int:
        """How many steps to run at ``now_s``; the schedule moves past them."""
        steps = 0
        while now_s >= self._next_s and steps < MAX_CATCH_UP_STEPS:
            self._next_s += self.dt_s
            steps += 1
        if now_s - self._next_s > DROP_BEHIND_S:
            self._next_s = now_s  # far behind: drop time, do not burst
        return steps


class SimLoop(abc.ABC):
    """One simulator's loop thread: its lifecycle, the calls onto it, and its loop.

    A subclass binds and closes its sockets (:meth:`_open`, :meth:`_close`), names the
    descriptors to read (:meth:`_readers`), how long to wait (:meth:`_timeout_s`) and
    its timed work (:meth:`_tick`), and may publish a snapshot (:meth:`_publish`).
    Every public method is safe to call from any thread.

    Args:
        error: The simulator's error type (already started, not running, no answer).
        name: What the messages call it (``"fleet"``, ``"mocap server"``).
        thread_name: The loop thread's name (``"sim-fleet"``).
        clock: Monotonic clock in seconds that paces the loop.
    """

    def __init__(
        self,
        *,
        error: type[Exception],
        name: str,
        thread_name: str,
        clock: Callable[[], float],
    ) -> None:
        self._error_type = error
        self._name = name
        self._thread_name = thread_name
        self._clock = clock
        self._calls = LoopCalls(error, name)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._by_hand = False
        self._error: BaseException | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Bind the sockets and start the loop thread.

        Raises:
            OSError: If a socket cannot be bound (nothing is left open then).
            The simulator's error: If it was already started.
        """
        self._claim()
        self._thread = threading.Thread(target=self._run, name=self._thread_name, daemon=True)
        self._thread.start()

    def open(self) -> None:
        """Bind the sockets without a loop thread: the calling thread turns the loop by
        hand with :meth:`run_once` (a test on a clock it steps itself).

        Raises:
            OSError: If a socket cannot be bound (nothing is left open then).
            The simulator's error: If it was already started.
        """
        self._claim()
        self._thread = threading.current_thread()
        self._by_hand = True

    def run_once(self, timeout_s: float = 0.0) -> None:
        """One turn of the loop, on the thread that :meth:`open` ed it.

        Waits at most ``timeout_s`` (real seconds) for a datagram or a call, handles
        what came, runs the calls, then the timed work at the clock's now.

        Raises:
            The simulator's error: Not opened by hand on this thread, or stopped.
        """
        if not self._by_hand or threading.current_thread() is not self._thread:
            raise self._error_type(f"{self._name} is not stepped by hand on this thread")
        if self._stop.is_set():
            raise self._error_type(f"{self._name} stopped")
        readers = self._readers()
        self._turn(readers, [*readers, self._calls.fileno()], timeout_s)

    def stop(self) -> None:
        """Stop the loop thread and close the sockets (idempotent)."""
        self._stop.set()
        self._calls.wake()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        self._close()
        self._calls.close()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """Whether the loop runs (its thread is alive; by hand: until stopped)."""
        if self._thread is None:
            return False
        if self._by_hand:
            return not self._stop.is_set()
        return self._thread.is_alive()

    @property
    def error(self) -> BaseException | None:
        """The exception that ended the loop thread, if one did."""
        return self._error

    # ------------------------------------------------------------------ the subclass's part

    @abc.abstractmethod
    def _open(self) -> None:
        """Bind the sockets (before the loop runs; on OSError leave nothing open)."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Close the sockets (idempotent; also when never opened)."""

    @abc.abstractmethod
    def _readers(self) -> Mapping[int, Callable[[], None]]:
        """The descriptors to watch, each with what to do when it is readable."""

    @abc.abstractmethod
    def _timeout_s(self, now_s: float) -> float:
        """How long the loop may wait at ``now_s`` before its timed work is due."""

    @abc.abstractmethod
    def _tick(self, now_s: float) -> None:
        """The timed work, once per turn, at ``now_s`` (after the calls)."""

    def _publish(self) -> None:  # noqa: B027 (an optional hook: most publish nothing)
        """Publish a snapshot for readers on other threads (after calls, before their
        callers hear back); nothing by default."""

    # ------------------------------------------------------------------ internals

    def _call(self, fn: Callable[[], _T], timeout_s: float = 5.0) -> _T:
        return self._calls.call(
            fn, loop=self._thread, running=self.running, cause=self._error, timeout_s=timeout_s
        )

    def _claim(self) -> None:
        if self._thread is not None:
            raise self._error_type(f"{self._name} already started")
        self._open()

    def _run(self) -> None:
        try:
            readers = self._readers()
            descriptors = [*readers, self._calls.fileno()]
            while not self._stop.is_set():
                self._turn(readers, descriptors, self._timeout_s(self._clock()))
        except BaseException as e:  # kept in .error and reported, never swallowed
            self._error = e
            label = self._thread_name.replace("-", " ")
            print(f"{label} loop died: {e!r}", file=sys.stderr, flush=True)
        finally:
            self._calls.fail_pending()

    def _turn(
        self, readers: Mapping[int, Callable[[], None]], descriptors: list[int], timeout_s: float
    ) -> None:
        wake = self._calls.fileno()
        readable, _, _ = select.select(descriptors, [], [], timeout_s)
        for fd in readable:
            if fd == wake:
                self._calls.drain_wake()
            else:
                readers[fd]()
        self._calls.run_pending(self._publish)  # a caller sees its change once answered
        self._tick(self._clock())
