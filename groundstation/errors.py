"""The project's one exception family.

Expected failures (an infeasible QP, an unconverged ADMM round) are values, not
exceptions; these classes are for malformed input and broken invariants.
"""

from __future__ import annotations

from pathlib import Path


class GroundStationError(Exception):
    """Base class of every error the ground station raises on purpose."""


class ConfigError(GroundStationError):
    """A configuration or scenario file that cannot be used as written.

    Attributes:
        path: The file (or ``"<builtin:name>"``/``"<arguments>"``) the value came from.
        key: Dotted key of the offending value, e.g. ``"flock.r_comm"``.
        reason: What is wrong with it.
    """

    def __init__(self, path: str | Path, key: str, reason: str) -> None:
        self.path = str(path)
        self.key = key
        self.reason = reason
        super().__init__(f"{self.path}: {key}: {reason}")


class ModelError(GroundStationError):
    """Inputs to the control mathematics that are malformed (wrong shape, NaN, ...)."""


class LogFormatError(GroundStationError):
    """A log file that is not a flight log of this project, or is damaged."""
