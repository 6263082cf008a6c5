"""The live source: a running station seen through :class:`OperatorControls`.

The dashboard never talks to a station any other way. It reads ``snapshot()`` on its
own timer and turns each operator key into an :class:`OperatorCommand`, which one
command thread hands to :func:`execute` (the calls block for up to a control period,
so they never run on the UI thread). This module holds the pure parts: the commands,
which mission step comes next, and the two-step kill confirmation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from groundstation.runtime.snapshot import OperatorControls, StationSnapshot

DEFAULT_SEQUENCE: Final = ("connect", "prearm", "arm", "takeoff", "flock", "land")
"""The mission steps of the built-in missions, in order."""

COMMANDS: Final = (
    "proceed",
    "pause",
    "resume",
    "hold",
    "land",
    "estop",
    "request_kill",
    "confirm_kill",
    "set_reference_velocity",
)
"""Every command name; each maps to exactly one :class:`OperatorControls` method."""


@dataclass(frozen=True, slots=True)
class OperatorCommand:
    """One operator action, as queued for the command thread.

    Attributes:
        name: One of :data:`COMMANDS`.
        vehicle_id: The vehicle (hold, land, estop, request_kill), None for all.
        token: The kill token (confirm_kill).
        velocity_mps: (vx, vy) reference velocity in m/s, world ENU (set_reference_velocity).
    """

    name: str
    vehicle_id: str | None = None
    token: str | None = None
    velocity_mps: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.name not in COMMANDS:
            raise ValueError(f"unknown operator command {self.name!r}")
        if self.name == "confirm_kill" and not self.token:
            raise ValueError("confirm_kill needs a token")
        if self.name == "set_reference_velocity" and self.velocity_mps is None:
            raise ValueError("set_reference_velocity needs velocity_mps")

    def describe(self) -> str:
        """Short human-readable form, e.g. ``hold v2`` or ``land all``."""
        target = self.vehicle_id or "all"
        if self.name in ("hold", "land", "estop"):
            return f"{self.name.replace('estop', 'e-stop')} {target}"
        if self.name == "request_kill":
            return f"kill request {target}"
        if self.name == "confirm_kill":
            return f"kill confirm (token {self.token})"
        if self.name == "set_reference_velocity" and self.velocity_mps is not None:
            vx, vy = self.velocity_mps
            return f"reference velocity ({vx:+.2f}, {vy:+.2f}) m/s"
        return self.name


def execute(controls: OperatorControls, command: OperatorCommand) -> str | None:
    """Run one command: call the one :class:`OperatorControls` method it names.

    Blocks as long as the station takes (at most a control period, by contract).

    Returns:
        The kill token for ``request_kill``; None otherwise.

    Raises:
        Whatever the station raises (``KillRejected``, ``UnknownVehicle``, ...).
    """
    name = command.name
    if name == "proceed":
        controls.proceed()
    elif name == "pause":
        controls.pause()
    elif name == "resume":
        controls.resume()
    elif name == "hold":
        if command.vehicle_id is None:
            raise ValueError("hold needs a vehicle")
        controls.hold(command.vehicle_id)
    elif name == "land":
        controls.land(command.vehicle_id)
    elif name == "estop":
        controls.request_estop(command.vehicle_id)
    elif name == "request_kill":
        return str(controls.request_kill(command.vehicle_id))
    elif name == "confirm_kill":
        assert command.token is not None  # checked in __post_init__
        controls.confirm_kill(command.token)
    elif name == "set_reference_velocity":
        assert command.velocity_mps is not None  # checked in __post_init__
        controls.set_reference_velocity(np.array(command.velocity_mps, dtype=np.float64))
    return None


def next_step(sequence: tuple[str, ...], phase: str | None, proceeded: int) -> str | None:
    """The mission step the next ``proceed()`` starts, or None after the last.

    Args:
        sequence: The mission's steps in order.
        phase: The snapshot's phase: the step running, or ``"ready: <step>"`` while
            the station waits for the operator to start that step.
        proceeded: How many ``proceed()`` calls the station accepted so far.
    """
    if phase is not None and phase.startswith("ready: "):
        waiting = phase.removeprefix("ready: ")
        if waiting in sequence:
            return waiting  # the station waits for the operator to start this step
    index = proceeded
    if phase in sequence:
        index = max(index, sequence.index(phase) + 1)
    return sequence[index] if index < len(sequence) else None


@dataclass(frozen=True, slots=True)
class PendingKill:
    """A kill waiting for its second key press.

    Attributes:
        vehicle_id: The vehicle, or None for all.
        requested_s: When the token arrived (app clock, s); the request time until then.
        token: The station's token, or None while ``request_kill`` is in flight.
    """

    vehicle_id: str | None
    requested_s: float
    token: str | None = None

    def remaining_s(self, now_s: float, window_s: float) -> float:
        """Seconds left to confirm (<= 0 once the window has passed)."""
        return self.requested_s + window_s - now_s


@dataclass(frozen=True, slots=True)
class LiveSource:
    """A running station for the dashboard.

    Attributes:
        controls: The station (anything with the :class:`OperatorControls` methods).
        sequence: Its mission steps, to show which one ``proceed`` starts next.
        kill_window_s: Time to press the kill key a second time, s (keep it within the
            station's ``kill_confirm_s``).
        reference_step_mps: Reference velocity change per arrow key, m/s.
        max_speed_mps: v̄, to which the station clamps the reference velocity (the
            arrow keys stop there too), or None if unknown.
    """

    controls: OperatorControls
    sequence: tuple[str, ...] = DEFAULT_SEQUENCE
    kill_window_s: float = 3.0
    reference_step_mps: float = 0.1
    max_speed_mps: float | None = None

    def snapshot(self) -> StationSnapshot | None:
        """The station's latest snapshot (a reference read; never blocks)."""
        return self.controls.snapshot()


__all__ = [
    "COMMANDS",
    "DEFAULT_SEQUENCE",
    "LiveSource",
    "OperatorCommand",
    "PendingKill",
    "execute",
    "next_step",
]
