"""Calls onto a simulator's loop thread: what the simulated fleet, the simulated
Crazyflies and the simulated mocap stream share.

Each simulator owns its state on one loop thread. Other threads (the fault-injection
commands, a test) act on it only through :meth:`LoopCalls.call`, which queues the
function for the loop, wakes it through a socket pair that its ``select`` watches, and
waits for the answer. The loop runs what is queued with :meth:`LoopCalls.run_pending`
and, when it ends, fails what is left with :meth:`LoopCalls.fail_pending`.
"""

from __future__ import annotations

import contextlib
import queue
import socket
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, TypeVar

__all__ = ["LoopCalls"]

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
