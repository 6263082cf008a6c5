"""Closed-loop runs of a flock controller against the double-integrator simulator."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from groundstation.control.base import FlockController
from groundstation.control.metrics import RunMetrics, proximity_edges, summarize
from groundstation.control.types import ControlOutput, FlockState, StepRecord
from groundstation.errors import ConfigError, ModelError
from sim.flock import advance_obstacles, step_flock
from sim.scenario import ARGUMENTS_SOURCE, Scenario

# Relative slack on ū when checking a controller's output: floating-point rounding of
# a saturated input is not a controller bug, anything beyond it is.
INPUT_BOUND_SLACK = 1e-9


@dataclass(frozen=True, slots=True)
class RunResult:
    """Everything one closed-loop run produced.

    Attributes:
        scenario: The scenario that was run.
        controller_name: ``name`` of the controller that flew it.
        records: One record per sample k = 0 .. steps-1, in order.
        metrics: :func:`~groundstation.control.metrics.summarize` of the records
            (α = 0: separation violations are counted against r_n itself).
    """

    scenario: Scenario
    controller_name: str
    records: tuple[StepRecord, ...]
    metrics: RunMetrics


def run_scenario(
    scenario: Scenario,
    controller: FlockController,
    *,
    steps: int | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
) -> RunResult:
    """Fly ``controller`` through ``scenario`` in simulated time.

    At every sample k the proximity edges (4) are computed from the measured
    positions, the controller is asked for inputs, the inputs are checked, a
    :class:`StepRecord` of sample k is handed to ``on_step``, and the flock (3), the
    reference and the obstacles (17) advance by T_s. The controller is reset first.

    Args:
        scenario: Initial state, reference, obstacles, limits and default length.
        controller: The controller under test.
        steps: Number of samples to run; ``scenario.steps`` if omitted.
        on_step: Called with each record as soon as it exists (logging, progress).

    Returns:
        The records and their metrics.

    Raises:
        ConfigError: If ``steps`` is not a positive integer (path ``"<arguments>"``).
        ModelError: If the controller returns inputs of the wrong shape, non-finite
            inputs or an input whose norm exceeds ū; the message names the controller.
    """
    n_steps = scenario.steps if steps is None else steps
    if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
        raise ConfigError(ARGUMENTS_SOURCE, "steps", f"must be an integer >= 1, got {n_steps!r}")
    flock = scenario.flock
    sample_time_s = flock.sample_time_s
    name = str(getattr(controller, "name", type(controller).__name__))

    controller.reset()
    state = scenario.initial_state
    reference = scenario.reference
    obstacles = scenario.obstacles
    records: list[StepRecord] = []
    for k in range(n_steps):
        edges = proximity_edges(state.position_m, flock.r_comm_m)
        output = controller.step(state, reference, obstacles)
        _check_output(output, state, flock.max_accel_mps2, name, k)
        record = StepRecord(
            k=k,
            t_s=k * sample_time_s,
            position_m=state.position_m,
            velocity_mps=state.velocity_mps,
            input_mps2=output.input_mps2,
            reference=reference,
            obstacles=obstacles,
            edges=edges,
            stats=output.stats,
            fallback_mask=output.fallback_mask,
        )
        records.append(record)
        if on_step is not None:
            on_step(record)
        state = step_flock(state, output.input_mps2, sample_time_s)
        reference = reference.at(sample_time_s)
        obstacles = advance_obstacles(obstacles, sample_time_s)

    return RunResult(
        scenario=scenario,
        controller_name=name,
        records=tuple(records),
        metrics=summarize(records, flock),
    )


def _check_output(
    output: ControlOutput, state: FlockState, max_accel_mps2: float, name: str, k: int
) -> None:
    """Refuse a controller output that no safe controller could produce."""
    if not isinstance(output, ControlOutput):
        raise ModelError(
            f"controller {name!r} at k={k}: returned {type(output).__name__}, not ControlOutput"
        )
    u = output.input_mps2
    if u.shape != state.position_m.shape:
        raise ModelError(
            f"controller {name!r} at k={k}: input shape {u.shape}, "
            f"expected {state.position_m.shape}"
        )
    if output.fallback_mask.shape != (state.n,):
        raise ModelError(
            f"controller {name!r} at k={k}: fallback_mask shape {output.fallback_mask.shape}, "
            f"expected {(state.n,)}"
        )
    finite = np.all(np.isfinite(u), axis=1)
    if not np.all(finite):
        bad = int(np.flatnonzero(~finite)[0])
        raise ModelError(f"controller {name!r} at k={k}: non-finite input for vehicle {bad}")
    norms = np.linalg.norm(u, axis=1)
    over = norms > max_accel_mps2 * (1.0 + INPUT_BOUND_SLACK)
    if np.any(over):
        bad = int(np.flatnonzero(over)[0])
        raise ModelError(
            f"controller {name!r} at k={k}: input norm {norms[bad]:.6g} m/s² of vehicle {bad} "
            f"exceeds ū = {max_accel_mps2:g} m/s²"
        )
