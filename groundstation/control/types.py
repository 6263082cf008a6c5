"""Frozen value types that cross module lines in the control core.

Arrays are in the world frame (ENU, metres, seconds); the leading axis indexes
vehicles or obstacles. Every array stored here is made read-only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def frozen_array(values: object, *, shape: tuple[int, ...] | None = None) -> FloatArray:
    """Return a read-only float64 copy of ``values`` (optionally checking its shape)."""
    out = np.array(values, dtype=np.float64, copy=True)
    if shape is not None and out.shape != shape:
        raise ValueError(f"expected shape {shape}, got {out.shape}")
    out.setflags(write=False)
    return out


@dataclass(frozen=True, slots=True)
class FlockState:
    """Measured state of all vehicles at one sample.

    Attributes:
        position_m: (n, m) positions q_i.
        velocity_mps: (n, m) velocities p_i.
    """

    position_m: FloatArray
    velocity_mps: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", frozen_array(self.position_m))
        object.__setattr__(self, "velocity_mps", frozen_array(self.velocity_mps))
        if self.position_m.shape != self.velocity_mps.shape or self.position_m.ndim != 2:
            raise ValueError("position_m and velocity_mps must both be (n, m)")

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return int(self.position_m.shape[0])

    @property
    def dim(self) -> int:
        """Spatial dimension m."""
        return int(self.position_m.shape[1])

    def stacked(self) -> FloatArray:
        """(n, 2m) states x_i = [q_i, p_i]."""
        return np.hstack([self.position_m, self.velocity_mps])


@dataclass(frozen=True, slots=True)
class Reference:
    """Common reference x_r(k) with constant velocity: x_r(k+1) = A x_r(k).

    Attributes:
        position_m: (m,) reference position.
        velocity_mps: (m,) reference velocity.
    """

    position_m: FloatArray
    velocity_mps: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", frozen_array(self.position_m))
        object.__setattr__(self, "velocity_mps", frozen_array(self.velocity_mps))

    def at(self, dt_s: float) -> Reference:
        """The reference ``dt_s`` seconds later (exact for constant velocity)."""
        return Reference(self.position_m + dt_s * self.velocity_mps, self.velocity_mps)

    def stacked(self) -> FloatArray:
        """(2m,) reference state [q_r, p_r]."""
        return np.concatenate([self.position_m, self.velocity_mps])


@dataclass(frozen=True, slots=True)
class Obstacle:
    """An uncooperative obstacle (16) with constant-velocity prediction (17).

    Attributes:
        position_m: (m,) position q_o now.
        velocity_mps: (m,) velocity; zeros for a static obstacle.
        radius_m: Required vehicle-obstacle distance r_o.
    """

    position_m: FloatArray
    velocity_mps: FloatArray
    radius_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", frozen_array(self.position_m))
        object.__setattr__(self, "velocity_mps", frozen_array(self.velocity_mps))

    def at(self, dt_s: float) -> Obstacle:
        """Predicted obstacle ``dt_s`` seconds later (17), constant velocity."""
        return Obstacle(
            self.position_m + dt_s * self.velocity_mps, self.velocity_mps, self.radius_m
        )


@dataclass(frozen=True, slots=True)
class ControlStats:
    """What one control step of a flock controller cost and how it ended.

    Attributes:
        iterations: ADMM iterations run (1 for single-shot controllers); with a local
            stop the most any vehicle ran.
        mean_vehicle_iterations: ADMM iterations per vehicle (solves of its P_i),
            averaged over the flock (1 for single-shot controllers).
        residual: Final consensus residual max_j ||x_j - z_j|| of (12); 0 if not ADMM.
        converged: Whether the stop criterion residual <= ε was met.
        compute_ms: Wall time of the whole step in milliseconds.
        solver_ms: Wall time spent inside QP solver calls in milliseconds.
        fallbacks: Vehicles that applied a fallback input this step.
        infeasible: Local (or central) QPs reported infeasible or unsolved this step.
        filtered: Vehicles whose safety filter changed ADMM's first input (DMPC with
            the filter; :mod:`~groundstation.control.committed`).
        kept: Vehicles that flew their previous commitment (no fresh plan of a vehicle
            in range, a failed filter, a late or departed controller).
        relaxed: Vehicles whose filter relaxed rows their shifted commitment missed.
        separation_bound_m: What the safety filter guarantees for the executed step: the
            smallest r_n + s_ij + s_ji over the pairs in range (s: each member's slack
            on its half); inf without the filter or without pairs.
    """

    iterations: int = 1
    residual: float = 0.0
    mean_vehicle_iterations: float = 1.0
    converged: bool = True
    compute_ms: float = 0.0
    solver_ms: float = 0.0
    fallbacks: int = 0
    infeasible: int = 0
    filtered: int = 0
    kept: int = 0
    relaxed: int = 0
    separation_bound_m: float = float("inf")


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """Inputs for all vehicles from one control step.

    Attributes:
        input_mps2: (n, m) accelerations u_i(k) to apply, inside ū.
        stats: How the step went.
        fallback_mask: (n,) True where the vehicle applied a fallback.
    """

    input_mps2: FloatArray
    stats: ControlStats
    fallback_mask: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __post_init__(self) -> None:
        object.__setattr__(self, "input_mps2", frozen_array(self.input_mps2))
        mask = np.array(self.fallback_mask, dtype=bool, copy=True)
        if mask.size == 0:
            mask = np.zeros(self.input_mps2.shape[0], dtype=bool)
        mask.setflags(write=False)
        object.__setattr__(self, "fallback_mask", mask)


@dataclass(frozen=True, slots=True)
class StepRecord:
    """Everything a run produces at one sample k, as logged and measured.

    Attributes:
        k: Sample index.
        t_s: Time k T_s in seconds.
        position_m: (n, m) vehicle positions at k.
        velocity_mps: (n, m) vehicle velocities at k.
        input_mps2: (n, m) inputs applied from k to k+1.
        reference: Reference x_r(k).
        obstacles: Obstacles at k.
        edges: Proximity-network edges (i, j), i < j, at k (4).
        stats: Controller statistics of the step.
        fallback_mask: (n,) vehicles that applied a fallback at k.
    """

    k: int
    t_s: float
    position_m: FloatArray
    velocity_mps: FloatArray
    input_mps2: FloatArray
    reference: Reference
    obstacles: tuple[Obstacle, ...]
    edges: tuple[tuple[int, int], ...]
    stats: ControlStats
    fallback_mask: NDArray[np.bool_]

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", frozen_array(self.position_m))
        object.__setattr__(self, "velocity_mps", frozen_array(self.velocity_mps))
        object.__setattr__(self, "input_mps2", frozen_array(self.input_mps2))
        mask = np.array(self.fallback_mask, dtype=bool, copy=True)
        mask.setflags(write=False)
        object.__setattr__(self, "fallback_mask", mask)
