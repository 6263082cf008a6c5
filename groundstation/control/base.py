"""The interface every flock controller implements."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from groundstation.control.types import ControlOutput, FlockState, Obstacle, Reference


class FlockController(Protocol):
    """Computes one input per vehicle from the measured flock state.

    Controllers may keep state between calls (warm starts, previous plans); call
    :meth:`reset` before reusing one for a new run.
    """

    name: str

    def step(
        self, state: FlockState, reference: Reference, obstacles: Sequence[Obstacle]
    ) -> ControlOutput:
        """Inputs u_i(k) for every vehicle, each within ū.

        Args:
            state: Measured positions (m) and velocities (m/s) at k, world frame.
            reference: Common reference x_r(k).
            obstacles: Obstacles known at k (positions now, constant-velocity prediction).
        """
        ...

    def reset(self) -> None:
        """Forget everything remembered from previous steps."""
        ...
