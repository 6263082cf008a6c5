"""The process shell shared by the simulators' command lines.

Each simulator (``sim.sitl``, ``sim.crazyflie``, ``sim.mocap``, ``sim.experiment``) is a
loop object with ``start``/``stop``/``running``/``error`` and a function that answers one
command line. :func:`serve_process` starts the loop, prints the banner lines and
``ready``, answers stdin commands (``ok ...`` / ``error ...``, one line each) on a thread
until ``quit``, and ends cleanly on SIGTERM or SIGINT; end of stdin is not a quit (a
parent may close it).
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from types import FrameType
from typing import Any, Protocol, TextIO


class Simulation(Protocol):
    """What :func:`serve_process` needs of a simulator's loop."""

    @property
    def running(self) -> bool:
        """Whether the loop thread runs."""
        ...

    @property
    def error(self) -> BaseException | None:
        """Why the loop died, if it did."""
        ...

    def start(self) -> None:
        """Bind the sockets and start the loop (raises OSError)."""
        ...

    def stop(self) -> None:
        """Stop the loop (idempotent)."""
        ...


Executor = Callable[[str], tuple[str, bool]]
"""Answers one command line: (the answer line, whether to quit)."""


def parse_command(line: str, arity: Mapping[str, int]) -> tuple[str, list[str]] | str:
    """A command line's name and arguments, checked against ``arity`` (name -> count).

    Returns:
        (name, arguments), or the answer line for an empty command, an unknown one or
        one with the wrong number of arguments.
    """
    words = line.split()
    if not words:
        return "error empty command"
    name, args = words[0], words[1:]
    if name not in arity:
        return f"error unknown command {name!r}"
    if len(args) != arity[name]:
        return f"error {name} takes {arity[name]} argument(s), got {len(args)}"
    return name, args


def serve_commands(execute: Executor, stdin: TextIO, stdout: TextIO, stop: threading.Event) -> None:
    """Answer commands from ``stdin`` until ``quit`` (sets ``stop``) or end of input.

    End of input does not set ``stop``.
    """
    for line in stdin:
        if not line.strip():
            continue
        answer, quit_now = execute(line)
        stdout.write(answer + "\n")
        stdout.flush()
        if quit_now:
            stop.set()
            return


def serve_process(
    simulation: Simulation,
    execute: Executor,
    banner: Callable[[], Sequence[str]],
    *,
    name: str,
    bind_error: str = "cannot bind the UDP ports",
) -> int:
    """Run ``simulation`` as this process until ``quit``, SIGTERM or SIGINT.

    Args:
        simulation: The loop (not started yet).
        execute: Answers one stdin command.
        banner: The lines printed before ``ready`` (called once the loop runs).
        name: Name of the stdin thread.
        bind_error: What to say when ``start`` raises OSError.

    Returns:
        0 on a clean exit, 1 if the sockets could not be bound or the loop died.
    """
    try:
        simulation.start()
    except OSError as e:
        print(f"error: {bind_error}: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():

        def _on_signal(signum: int, frame: FrameType | None) -> None:
            stop.set()

        for signum in (signal.SIGTERM, signal.SIGINT):
            previous[signum] = signal.signal(signum, _on_signal)
    try:
        for line in banner():
            print(line)
        print("ready", flush=True)
        reader = threading.Thread(
            target=serve_commands,
            args=(execute, sys.stdin, sys.stdout, stop),
            name=name,
            daemon=True,  # blocked in a read at exit; nothing to clean up in it
        )
        reader.start()
        while not stop.wait(0.2):
            if not simulation.running:
                print(f"error: simulation loop died: {simulation.error!r}", file=sys.stderr)
                return 1
        return 0
    finally:
        simulation.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


__all__ = ["Executor", "Simulation", "parse_command", "serve_commands", "serve_process"]
