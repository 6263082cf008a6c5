"""Errors of the safety layer: misuse of the supervisor and rejected operator commands.

Interlock conditions (a breached fence, a lost link) are not exceptions: they are
:class:`~groundstation.safety.monitors.InterlockEvent` values. These classes are for
malformed calls and for operator commands the supervisor refuses.
"""

from __future__ import annotations

from groundstation.errors import GroundStationError


class SafetyError(GroundStationError):
    """The safety layer was called in a way it cannot honour.

    Attributes:
        reason: What is wrong.
    """

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class UnknownVehicle(SafetyError):
    """A vehicle id the supervisor was not built with.

    Attributes:
        vehicle_id: The unknown id.
    """

    def __init__(self, vehicle_id: str, known: tuple[str, ...]) -> None:
        super().__init__(f"unknown vehicle {vehicle_id!r} (known: {', '.join(known)})")
        self.vehicle_id = vehicle_id


class KillRejected(SafetyError):
    """A kill confirmation that does not match a live request.

    Attributes:
        token: The token that was presented.
    """

    def __init__(self, token: str, reason: str) -> None:
        super().__init__(f"kill not confirmed (token {token!r}): {reason}")
        self.token = token
