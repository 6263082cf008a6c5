"""Flocking performance indices of the paper (Sec. IV-VI) and a run summary.

Pure numpy on the project's frozen types. Conventions:

* positions are (n, m) arrays in metres, velocities (n, m) in m/s, inputs (n, m) in
  m/s², all in the world frame; states are stacked x_i = [q_i, p_i] (2m,);
* distances are Euclidean 2-norms; a vehicle-obstacle *distance* is measured from
  the vehicle to the obstacle centre, its *clearance* is that distance minus the
  obstacle radius (negative inside);
* the minimum of an empty set (one vehicle, no obstacles) is ``inf``, the maximum of
  an empty set is ``0.0``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.control.params import FlockParams
from groundstation.control.types import FloatArray, Obstacle, StepRecord
from groundstation.errors import ModelError

Edge = tuple[int, int]

# Tolerances of the violation counts in :func:`summarize`.
DISTANCE_TOLERANCE_M = 1e-9
LIMIT_TOLERANCE = 1e-6
# Fraction of the run, at its end, over which the settled tracking error is averaged.
TAIL_FRACTION = 0.2


def q_weights(flock: FlockParams) -> FloatArray:
    """Diagonal of Q = diag(q_p I_m, q_v I_m) as a (2m,) array."""
    return np.concatenate(
        [np.full(flock.dim, flock.q_position), np.full(flock.dim, flock.q_velocity)]
    )


def tracking_error(
    state_stacked: FloatArray, reference_stacked: FloatArray, q_weights: FloatArray
) -> float:
    """Flock tracking error e(k) = (1/n) Σ_i ||x_i(k) - x_r(k)||_Q of (15).

    ``||v||_Q = sqrt(vᵀ Q v)`` is the Q-norm (not squared), with Q diagonal.

    Args:
        state_stacked: (n, 2m) vehicle states [q_i, p_i] in m and m/s.
        reference_stacked: (2m,) reference state [q_r, p_r] in m and m/s.
        q_weights: (2m,) non-negative diagonal of Q (see :func:`q_weights`).

    Returns:
        e(k) in the units of the weighted state (m and m/s mixed by Q); 0 for n = 0.

    Raises:
        ModelError: On mismatched shapes or negative weights.
    """
    x = np.asarray(state_stacked, dtype=np.float64)
    xr = np.asarray(reference_stacked, dtype=np.float64)
    w = np.asarray(q_weights, dtype=np.float64)
    if x.ndim != 2 or xr.shape != (x.shape[1],) or w.shape != xr.shape:
        raise ModelError(
            f"tracking_error: shapes {x.shape}, {xr.shape}, {w.shape} do not match (n, 2m), "
            "(2m,), (2m,)"
        )
    if np.any(w < 0.0):
        raise ModelError("tracking_error: Q weights must be non-negative")
    if x.shape[0] == 0:
        return 0.0
    delta = x - xr
    return float(np.mean(np.sqrt(np.sum(w * delta * delta, axis=1))))


def _pairwise_distances(position_m: FloatArray) -> FloatArray:
    q = np.asarray(position_m, dtype=np.float64)
    if q.ndim != 2:
        raise ModelError(f"positions must be (n, m), got shape {q.shape}")
    diff = q[:, None, :] - q[None, :, :]
    return np.asarray(np.sqrt(np.sum(diff * diff, axis=-1)), dtype=np.float64)


def proximity_edges(position_m: FloatArray, r_comm_m: float) -> tuple[Edge, ...]:
    """Edges of the proximity network (4): pairs closer than r_c, strictly.

    Args:
        position_m: (n, m) vehicle positions in m.
        r_comm_m: Proximity-network radius r_c in m.

    Returns:
        Pairs (i, j) with i < j and d_ij < r_c, sorted by i then j. Each undirected
        edge appears once.
    """
    d = _pairwise_distances(position_m)
    rows, cols = np.nonzero(np.triu(d < r_comm_m, k=1))
    return tuple((int(i), int(j)) for i, j in zip(rows, cols, strict=True))


def deviation_energy(position_m: FloatArray, edges: Sequence[Edge], r_sep_m: float) -> float:
    """Deviation energy v(k) of Sec. VI-B, exactly as the paper writes it.

    v(k) = 1 / (|E(k)| + 1) · Σ_{i∈V} Σ_{j∈N_i} (||q_i - q_j|| - r_n)².

    Convention: the double sum visits every undirected edge twice (once from each
    end, since j ∈ N_i ⇔ i ∈ N_j) while |E(k)| counts it once, so this equals
    2 Σ_{(i,j)∈E} (d_ij - r_n)² / (|E| + 1). Zero when there are no edges.

    Args:
        position_m: (n, m) vehicle positions in m.
        edges: Undirected edges (i, j), each listed once (as :func:`proximity_edges`).
        r_sep_m: Lattice distance r_n in m.

    Returns:
        v(k) in m².
    """
    if len(edges) == 0:
        return 0.0
    q = np.asarray(position_m, dtype=np.float64)
    idx = np.asarray(edges, dtype=np.intp)
    d = np.linalg.norm(q[idx[:, 0]] - q[idx[:, 1]], axis=1)
    # Double sum over i and j ∈ N_i: each undirected edge counted twice.
    return float(2.0 * np.sum((d - r_sep_m) ** 2) / (len(edges) + 1))


def min_pairwise_distance(position_m: FloatArray) -> float:
    """Smallest distance between two vehicles in m (``inf`` for fewer than two)."""
    d = _pairwise_distances(position_m)
    n = d.shape[0]
    if n < 2:
        return math.inf
    return float(np.min(d[np.triu_indices(n, k=1)]))


def _obstacle_distances(position_m: FloatArray, obstacles: Sequence[Obstacle]) -> FloatArray:
    """(n, n_obstacles) vehicle-to-obstacle-centre distances in m."""
    q = np.asarray(position_m, dtype=np.float64)
    if q.ndim != 2:
        raise ModelError(f"positions must be (n, m), got shape {q.shape}")
    if len(obstacles) == 0:
        return np.zeros((q.shape[0], 0))
    centres = np.stack([o.position_m for o in obstacles])
    if centres.shape[1] != q.shape[1]:
        raise ModelError("obstacle and vehicle positions have different dimensions")
    return np.asarray(np.linalg.norm(q[:, None, :] - centres[None, :, :], axis=-1))


def min_obstacle_distance(position_m: FloatArray, obstacles: Sequence[Obstacle]) -> float:
    """Smallest vehicle-to-obstacle-centre distance in m (``inf`` if none)."""
    d = _obstacle_distances(position_m, obstacles)
    return float(np.min(d)) if d.size else math.inf


def min_obstacle_clearance(position_m: FloatArray, obstacles: Sequence[Obstacle]) -> float:
    """Smallest centre distance minus that obstacle's radius r_o, in m (``inf`` if none).

    Negative when a vehicle is closer than the required distance (16).
    """
    d = _obstacle_distances(position_m, obstacles)
    if d.size == 0:
        return math.inf
    radii = np.array([o.radius_m for o in obstacles], dtype=np.float64)
    return float(np.min(d - radii[None, :]))


def max_speed(velocity_mps: FloatArray) -> float:
    """Largest vehicle speed ||p_i|| in m/s (0 for no vehicles)."""
    p = np.asarray(velocity_mps, dtype=np.float64)
    return float(np.max(np.linalg.norm(p, axis=1))) if p.shape[0] else 0.0


def max_input(input_mps2: FloatArray) -> float:
    """Largest input norm ||u_i|| in m/s² (0 for no vehicles)."""
    u = np.asarray(input_mps2, dtype=np.float64)
    return float(np.max(np.linalg.norm(u, axis=1))) if u.shape[0] else 0.0


@dataclass(frozen=True, slots=True)
class RunMetrics:
    """Summary of one closed-loop run (see :func:`summarize` for tolerances).

    Attributes:
        steps: Number of recorded samples.
        min_separation_m: Smallest vehicle-vehicle distance over the run, m.
        separation_violations: Samples-and-pairs (k, i, j) closer than r_n - α.
        min_obstacle_distance_m: Smallest vehicle-to-obstacle-centre distance, m.
        min_obstacle_clearance_m: Smallest centre distance minus radius, m.
        obstacle_violations: Samples-vehicles-obstacles (k, i, o) closer than r_o.
        max_speed_mps: Largest speed ||p_i(k)||, m/s.
        max_input_mps2: Largest applied input ||u_i(k)||, m/s².
        speed_violations: Samples-vehicles (k, i) faster than v̄.
        input_violations: Samples-vehicles (k, i) with input above ū.
        final_tracking_error: e(k) (15) at the last sample.
        tail_tracking_error: Mean e(k) over the last 20 % of the samples.
        mean_deviation_energy: Mean v(k) over the run, m².
        mean_edges: Mean |E(k)|.
        mean_iterations: Mean ADMM iterations per step.
        max_iterations: Largest ADMM iteration count of one step.
        mean_vehicle_iterations: Mean over steps of the ADMM iterations per vehicle
            (with a local stop, fewer than ``mean_iterations``).
        max_residual: Largest final consensus residual of one step.
        total_fallbacks: Sum over steps of the vehicles that applied a fallback.
        total_infeasible: Sum over steps of QPs reported infeasible or unsolved.
        median_compute_ms: Median wall time of a control step, ms.
        p95_compute_ms: 95th percentile of the control-step wall time, ms.
        median_solver_ms: Median time inside QP solver calls per step, ms.
    """

    steps: int
    min_separation_m: float
    separation_violations: int
    min_obstacle_distance_m: float
    min_obstacle_clearance_m: float
    obstacle_violations: int
    max_speed_mps: float
    max_input_mps2: float
    speed_violations: int
    input_violations: int
    final_tracking_error: float
    tail_tracking_error: float
    mean_deviation_energy: float
    mean_edges: float
    mean_iterations: float
    max_iterations: int
    mean_vehicle_iterations: float
    max_residual: float
    total_fallbacks: int
    total_infeasible: int
    median_compute_ms: float
    p95_compute_ms: float
    median_solver_ms: float


def summarize(
    records: Sequence[StepRecord], flock: FlockParams, alpha_m: float = 0.0
) -> RunMetrics:
    """Summarise a run from its per-step records.

    Violations are counted with small tolerances so that a constraint met to solver
    precision is not a violation: a separation violation is a pair with
    d_ij < r_n - α - 1e-9 (α the relaxation of (14), 0 without tightening), an obstacle
    violation a centre distance < r_o - 1e-9 (each obstacle's own radius), a speed or
    input violation a norm > v̄ + 1e-6 or > ū + 1e-6. Deviation energy and edge counts
    use the edges stored in the records.

    Args:
        records: The samples of the run in order (at least one).
        flock: Limits, radii and Q weights of the run.
        alpha_m: Separation relaxation α in m (>= 0).

    Returns:
        The run's metrics.

    Raises:
        ModelError: If there are no records or α is negative or not finite.
    """
    if len(records) == 0:
        raise ModelError("summarize: no records")
    if not math.isfinite(alpha_m) or alpha_m < 0.0:
        raise ModelError(f"summarize: alpha_m must be finite and >= 0, got {alpha_m}")
    series = time_series(records, flock)
    sep_bound = flock.r_sep_m - alpha_m - DISTANCE_TOLERANCE_M
    sep_violations = 0
    obs_violations = 0
    speed_violations = 0
    input_violations = 0
    min_clearance = math.inf
    for record in records:
        d = _pairwise_distances(record.position_m)
        sep_violations += int(np.count_nonzero(np.triu(d < sep_bound, k=1)))
        if record.obstacles:
            do = _obstacle_distances(record.position_m, record.obstacles)
            radii = np.array([o.radius_m for o in record.obstacles], dtype=np.float64)
            obs_violations += int(np.count_nonzero(do < radii[None, :] - DISTANCE_TOLERANCE_M))
            min_clearance = min(min_clearance, float(np.min(do - radii[None, :])))
        speeds = np.linalg.norm(record.velocity_mps, axis=1)
        inputs = np.linalg.norm(record.input_mps2, axis=1)
        speed_violations += int(np.count_nonzero(speeds > flock.max_speed_mps + LIMIT_TOLERANCE))
        input_violations += int(np.count_nonzero(inputs > flock.max_accel_mps2 + LIMIT_TOLERANCE))

    steps = len(records)
    tail = max(1, math.ceil(TAIL_FRACTION * steps))
    errors = series["tracking_error"]
    iterations = np.array([r.stats.iterations for r in records], dtype=np.float64)
    compute_ms = np.array([r.stats.compute_ms for r in records], dtype=np.float64)
    solver_ms = np.array([r.stats.solver_ms for r in records], dtype=np.float64)
    return RunMetrics(
        steps=steps,
        min_separation_m=float(np.min(series["min_separation_m"])),
        separation_violations=sep_violations,
        min_obstacle_distance_m=float(np.min(series["min_obstacle_distance_m"])),
        min_obstacle_clearance_m=min_clearance,
        obstacle_violations=obs_violations,
        max_speed_mps=float(np.max(series["max_speed_mps"])),
        max_input_mps2=float(np.max(series["max_input_mps2"])),
        speed_violations=speed_violations,
        input_violations=input_violations,
        final_tracking_error=float(errors[-1]),
        tail_tracking_error=float(np.mean(errors[-tail:])),
        mean_deviation_energy=float(np.mean(series["deviation_energy"])),
        mean_edges=float(np.mean(series["edges"])),
        mean_iterations=float(np.mean(iterations)),
        max_iterations=int(max(r.stats.iterations for r in records)),
        mean_vehicle_iterations=float(np.mean([r.stats.mean_vehicle_iterations for r in records])),
        max_residual=float(max(r.stats.residual for r in records)),
        total_fallbacks=int(sum(r.stats.fallbacks for r in records)),
        total_infeasible=int(sum(r.stats.infeasible for r in records)),
        median_compute_ms=float(np.median(compute_ms)),
        p95_compute_ms=float(np.percentile(compute_ms, 95)),
        median_solver_ms=float(np.median(solver_ms)),
    )


def time_series(records: Sequence[StepRecord], flock: FlockParams) -> dict[str, FloatArray]:
    """Per-sample indices of a run, one read-only (K,) array per key.

    Keys: ``"k"`` (sample index), ``"t_s"`` (s), ``"tracking_error"`` (e(k), (15)),
    ``"deviation_energy"`` (v(k), m², double-counting convention of
    :func:`deviation_energy`), ``"edges"`` (|E(k)| of the recorded edges),
    ``"min_separation_m"``, ``"min_obstacle_distance_m"`` (centre distance, ``inf``
    without obstacles), ``"max_speed_mps"``, ``"max_input_mps2"``.

    Args:
        records: The samples of the run in order.
        flock: Radii and Q weights of the run.

    Returns:
        Mapping from index name to its values, in sample order.
    """
    w = q_weights(flock)
    columns: dict[str, list[float]] = {
        "k": [],
        "t_s": [],
        "tracking_error": [],
        "deviation_energy": [],
        "edges": [],
        "min_separation_m": [],
        "min_obstacle_distance_m": [],
        "max_speed_mps": [],
        "max_input_mps2": [],
    }
    for record in records:
        stacked = np.hstack([record.position_m, record.velocity_mps])
        columns["k"].append(float(record.k))
        columns["t_s"].append(record.t_s)
        columns["tracking_error"].append(tracking_error(stacked, record.reference.stacked(), w))
        columns["deviation_energy"].append(
            deviation_energy(record.position_m, record.edges, flock.r_sep_m)
        )
        columns["edges"].append(float(len(record.edges)))
        columns["min_separation_m"].append(min_pairwise_distance(record.position_m))
        columns["min_obstacle_distance_m"].append(
            min_obstacle_distance(record.position_m, record.obstacles)
        )
        columns["max_speed_mps"].append(max_speed(record.velocity_mps))
        columns["max_input_mps2"].append(max_input(record.input_mps2))
    out: dict[str, FloatArray] = {}
    for key, values in columns.items():
        array = np.array(values, dtype=np.float64)
        array.setflags(write=False)
        out[key] = array
    return out
