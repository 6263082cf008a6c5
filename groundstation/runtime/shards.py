"""Controller workers in child processes: the same workers under another interpreter lock.

In one interpreter the controller threads take turns on one lock, so the local problems
of a flock are solved one after another however many CPUs there are (DAQP releases the
lock, but most of a step is Python around it). :class:`~groundstation.runtime.threaded.
ThreadedDmpc` can place some of its workers in child processes, one per CPU: each child
runs the same :class:`~groundstation.runtime.workers.ControllerWorker` threads with
their own mailboxes, and the mailboxes of vehicles in another process are ends of a
pipe (:class:`PipeInbox`). Nothing else changes: the messages are those of the threads,
and no worker reads another's memory, here because it cannot.

Every process has one duplex pipe to the station; a message between two children goes
through the station's reader thread. A message on a pipe is ``(destination, payload)``:
a vehicle index, or :data:`COORDINATOR`.

A child that dies (or never starts) loses only its own vehicles' results: the pipe
closes, deliveries to it are dropped, and the coordinator's deadline ends the step as
for a dead thread (``FlockStepResult.late``).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import traceback
from collections.abc import Callable, Collection, Iterator
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from groundstation.control.params import AdmmParams, FlockParams
from groundstation.runtime.transport import Inbox, Mailbox, QueueTransport, RemoteInbox
from groundstation.runtime.workers import ControllerWorker, Shutdown, default_controllers

COORDINATOR = -1
"""Destination of messages for the coordinator (residual reports, results)."""
_CLOSE = -2
"""Destination of the station's request that the child end."""
_INIT = -3
"""Destination of the start-up message: (flock, admm, n, vehicles, cpu)."""
_BATCH = -4
"""Destination of a list of ``(destination, message)`` sent in one write."""


class PipeInbox(RemoteInbox):
    """The inbox of ``destination`` in another process: ``put`` sends it down the pipe."""


class PipeLink:
    """One end of a pipe, shared by the threads that send on it."""

    def __init__(self, conn: Connection) -> None:
        self._conn = conn
        self._lock = threading.Lock()
        self.open = True

    def send(self, destination: int, message: object) -> None:
        """Send ``(destination, message)``; marks the link closed on a broken pipe."""
        if not self.open:
            return
        with self._lock:
            try:
                self._conn.send((destination, message))
            except (OSError, EOFError, ValueError):
                self.open = False

    def send_batch(self, items: list[tuple[int, object]]) -> None:
        """Send several ``(destination, message)`` in one write."""
        if len(items) == 1:
            self.send(*items[0])
        elif items:
            self.send(_BATCH, items)

    def receive(self) -> tuple[int, Any] | None:
        """The next ``(destination, message)``, or None once the pipe is closed."""
        try:
            got = self._conn.recv()
        except (OSError, EOFError, ValueError):
            self.open = False
            return None
        return got

    def messages(self) -> Iterator[tuple[int, Any]]:
        """Every ``(destination, message)`` received, batches taken apart, until the
        pipe closes."""
        while (got := self.receive()) is not None:
            destination, message = got
            if destination == _BATCH:
                yield from message
            else:
                yield destination, message

    def poll(self, timeout_s: float) -> bool:
        """Whether something can be received within ``timeout_s``."""
        try:
            return self.open and self._conn.poll(timeout_s)
        except (OSError, EOFError, ValueError):
            self.open = False
            return False

    def inbox(self, destination: int) -> PipeInbox:
        """The inbox of ``destination`` at the other end."""
        return PipeInbox(self, destination)

    def close(self) -> None:
        """Close this end."""
        self.open = False
        self._conn.close()


def _serve(link: PipeLink) -> None:
    """A controller process: the workers of the vehicles the station names."""
    got = link.receive()
    if got is None or got[0] != _INIT:
        return
    flock, admm, n_vehicles, vehicles, cpu = got[1]
    try:
        if cpu is not None and hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {cpu})
        every = default_controllers(flock, admm, n_vehicles)
        controllers = [c for c in every if c.vehicle in vehicles]
        boxes = {c.vehicle: Mailbox() for c in controllers}
        routes: dict[int, Inbox] = {i: boxes.get(i) or link.inbox(i) for i in range(n_vehicles)}
        transport = QueueTransport(routes)
        workers = [
            ControllerWorker(
                c, boxes[c.vehicle], transport, link.inbox(COORDINATOR), admm.max_iterations
            )
            for c in controllers
        ]
        for w in workers:
            w.start()
    except Exception:
        link.send(COORDINATOR, ("error", traceback.format_exc(limit=6)))
        return
    link.send(COORDINATOR, ("ready", os.getpid()))
    for destination, message in link.messages():
        if destination == _CLOSE:
            break
        box = boxes.get(destination)
        if box is not None:
            box.put(message)
    for box in boxes.values():
        box.put(Shutdown())
    for w in workers:
        w.join(2.0)


class ControllerProcess:
    """A child process holding the workers of some vehicles (the station's handle).

    The child is ``python -m groundstation.runtime.shards FD`` with one end of a socket
    pair (not :mod:`multiprocessing`'s spawn, which would import the station's own main
    module again). Started at once; :meth:`wait_ready` waits for its workers (the child
    imports numpy and builds its controllers, a second or two). Until then nothing but
    the start-up message goes to it.

    Args:
        flock: Model, limits and radii.
        admm: ADMM settings.
        n_vehicles: Vehicles of the flock (indices 0..n-1).
        vehicles: The indices whose workers the child runs.
        cpu: The CPU the child keeps to, or None for any.
    """

    def __init__(
        self,
        flock: FlockParams,
        admm: AdmmParams,
        n_vehicles: int,
        vehicles: Collection[int],
        cpu: int | None,
    ) -> None:
        self.vehicles = tuple(sorted(vehicles))
        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # where groundstation/ is
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        with theirs:
            self._process = subprocess.Popen(
                [sys.executable, "-m", "groundstation.runtime.shards", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
                env=env,
            )
        self.link = PipeLink(Connection(ours.detach()))
        self.link.send(_INIT, (flock, admm, n_vehicles, self.vehicles, cpu))
        self._reader: threading.Thread | None = None
        self.ready = False
        self.error: str | None = None

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self._process.pid

    @property
    def alive(self) -> bool:
        """Whether the child runs and its pipe is open."""
        return self._process.poll() is None and self.link.open

    def wait_ready(
        self,
        timeout_s: float,
        deliver: Callable[[int, object], None],
        on_end: Callable[[ControllerProcess], None],
    ) -> bool:
        """Wait until the child's workers run, then hand what it sends to ``deliver``
        (and itself to ``on_end`` once its pipe closes).

        Returns False (and ends the child) if it failed to start or took longer than
        ``timeout_s``; ``error`` says why.
        """
        if self.ready:
            return True
        got = self.link.receive() if self.link.poll(timeout_s) else None
        status = got[1] if got is not None and isinstance(got[1], tuple) else None
        if status is None or status[0] != "ready":
            self.error = (
                str(status[1])
                if status is not None
                else (f"no answer within {timeout_s:g} s (exit code {self._process.poll()})")
            )
            self.close()
            return False
        self.ready = True
        self._reader = threading.Thread(
            target=self._read, args=(deliver, on_end), name=f"controllers-{self.pid}", daemon=True
        )
        self._reader.start()
        return True

    def _read(
        self, deliver: Callable[[int, object], None], on_end: Callable[[ControllerProcess], None]
    ) -> None:
        for destination, message in self.link.messages():
            deliver(destination, message)
        on_end(self)

    def inbox(self, vehicle: int) -> PipeInbox:
        """The inbox of one of the child's vehicles."""
        return self.link.inbox(vehicle)

    def close(self, timeout_s: float = 2.0) -> None:
        """Ask the child to end its workers and exit; end it if it does not."""
        self.link.send(_CLOSE, None)
        try:
            self._process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait(timeout_s)
        self.link.close()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout_s)

    def kill(self) -> None:
        """End the child at once (what a crash does; fault tests use it)."""
        self._process.kill()
        self._process.wait(5.0)


def controller_processes(setting: int, n_vehicles: int, cpus: int) -> int:
    """How many processes run the controller workers (the station's included).

    ``setting`` is the mission's ``controller_processes``: 0 picks one per CPU the
    station may use, at most one per vehicle; a positive value is taken as given
    (at most one per vehicle).
    """
    wanted = setting if setting > 0 else cpus
    return max(1, min(wanted, n_vehicles))


def main(argv: list[str] | None = None) -> None:
    """``python -m groundstation.runtime.shards FD``: serve the socket at file descriptor FD."""
    args = sys.argv[1:] if argv is None else argv
    link = PipeLink(Connection(int(args[0])))
    try:
        _serve(link)
    finally:
        link.close()


__all__ = [
    "COORDINATOR",
    "ControllerProcess",
    "PipeInbox",
    "PipeLink",
    "controller_processes",
]


if __name__ == "__main__":
    main()
