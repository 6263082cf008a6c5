"""Figures of the paper drawn from flight logs (Figs. 1-5, 6-8 and 11-14).

Each function writes PNG files and returns their paths. Matplotlib is imported
lazily inside the functions and drives an Agg canvas attached to each figure, so
importing this module is cheap, no pyplot state or global backend is touched, and
plots can be drawn from any thread or a headless machine.

Vehicles are labelled by their log id, ``v0`` ... ``v{n-1}`` (the paper counts
from ``v1``). Thresholds come from the run metadata (``r_sep_m`` = r_n,
``r_comm_m`` = r_c, ``max_speed_mps`` = v̄, ``max_accel_mps2`` = ū) and from the
logged obstacle radii (r_o); a threshold missing from the metadata is not drawn.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np

from groundstation.control import metrics
from groundstation.control.types import FloatArray
from groundstation.log.mcap_log import FlightLog

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "plot_experiment",
    "plot_flight_log",
    "plot_monte_carlo",
    "plot_scaling",
    "tracking_error",
]

MONTE_CARLO_KEYS: Final = ("tracking_error", "deviation_energy", "edges")
"""Curves each controller of :func:`plot_monte_carlo` provides (plus optional ``*_std``)."""

_DPI: Final = 150
_WIDTH_IN: Final = 7.0
_TRAJECTORY_GREY: Final = "0.8"
_VEHICLE_RED: Final = "tab:red"
_OBSTACLE_BLUE: Final = "tab:blue"


# --------------------------------------------------------------------------- numbers


def tracking_error(log: FlightLog) -> FloatArray:
    """Flock tracking error e(k) of (15) at every step, with Q = I on [q, p].

    e(k) = (1/n) Σ_i ||x_i(k) - x_r(k)||_Q with ||x||_Q = sqrt(xᵀ Q x), computed by
    :func:`groundstation.control.metrics.tracking_error`; with Q = I, position error
    (m) and velocity error (m/s) add in one Euclidean norm. Every vehicle tracks the
    same reference point, so e(k) settles to the size of the packed flock, not 0.

    Args:
        log: The run.

    Returns:
        (K,) tracking error per step.
    """
    identity = np.ones(2 * log.dim)
    states = np.concatenate([log.position_m, log.velocity_mps], axis=2)
    references = np.concatenate([log.reference_position_m, log.reference_velocity_mps], axis=1)
    return np.array(
        [
            metrics.tracking_error(x, x_r, identity)
            for x, x_r in zip(states, references, strict=True)
        ]
    )


def _pair_distances(position_m: FloatArray) -> FloatArray:
    """(K, n, n) distances ||q_i - q_j|| in m."""
    diff = position_m[:, :, None, :] - position_m[:, None, :, :]
    return np.asarray(np.linalg.norm(diff, axis=-1), dtype=np.float64)


def _obstacle_distances(log: FlightLog) -> FloatArray:
    """(K, n, n_o) distances ||q_i - q_o|| in m."""
    diff = log.position_m[:, :, None, :] - log.obstacle_position_m[:, None, :, :]
    return np.asarray(np.linalg.norm(diff, axis=-1), dtype=np.float64)


def _snapshot_indices(n_steps: int, count: int) -> list[int]:
    """Up to ``count`` evenly spaced step indices including the first and last."""
    steps = np.rint(np.linspace(0, n_steps - 1, max(count, 1))).astype(int)
    return sorted(set(steps.tolist()))


# --------------------------------------------------------------------------- drawing


def _figure(nrows: int = 1, *, height_in: float = 4.5) -> tuple[Figure, list[Axes]]:
    """A figure with its own Agg canvas (no pyplot, no global backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(_WIDTH_IN, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, 1, sharex=nrows > 1, squeeze=False)
    return fig, [axes[r, 0] for r in range(nrows)]


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_DPI)
    return path


def _vehicle_colors(n: int) -> list[tuple[float, float, float, float]]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"] if n <= 10 else colormaps["turbo"]
    return [cmap(i if n <= 10 else i / max(n - 1, 1)) for i in range(n)]


def _threshold(ax: Axes, value: float | None, label: str, color: str) -> None:
    if value is not None:
        ax.axhline(value, linestyle="--", color=color, linewidth=1.2, label=label)


def _legend(ax: Axes, entries: int) -> None:
    # Outside the axes, right: a legend must never hide a threshold crossing.
    ax.legend(
        fontsize="x-small",
        ncol=max(1, -(-entries // 16)),
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        borderaxespad=0.0,
    )


def _empty(ax: Axes, message: str) -> None:
    ax.text(0.5, 0.5, message, transform=ax.transAxes, ha="center", va="center")


def _time_axis(ax: Axes) -> None:
    ax.set_xlabel("time t (s)")
    ax.grid(True, alpha=0.3)


def _draw_plane(
    ax: Axes,
    log: FlightLog,
    snapshots: Sequence[int],
    *,
    colored: bool,
) -> None:
    """Trajectories, snapshots, links, obstacles and reference in the x-y plane.

    Args:
        ax: Axes to draw on.
        log: The run (3-D runs are projected on x-y).
        snapshots: Step indices at which vehicles, links and obstacles are drawn.
        colored: One color per vehicle (Fig. 11) instead of grey paths and red
            vehicles (Fig. 1); the obstacle path is then drawn dashed blue.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    q = log.position_m[:, :, :2]
    colors = _vehicle_colors(log.n)
    for i in range(log.n):
        ax.plot(q[:, i, 0], q[:, i, 1], color=colors[i] if colored else _TRAJECTORY_GREY, lw=1.0)
    ref = log.reference_position_m[:, :2]
    ax.plot(ref[:, 0], ref[:, 1], color=_OBSTACLE_BLUE, lw=1.0, linestyle=":")
    obstacles = log.obstacle_position_m[:, :, :2]
    if colored:
        for o in range(log.n_obstacles):
            ax.plot(obstacles[:, o, 0], obstacles[:, o, 1], "--", color=_OBSTACLE_BLUE, lw=1.2)
    drawn_at: dict[int, FloatArray] = {}
    for s in snapshots:
        for i, j in log.edges[s]:
            ax.plot(q[s, [i, j], 0], q[s, [i, j], 1], "k--", lw=0.8, zorder=2)
        ax.scatter(
            q[s, :, 0],
            q[s, :, 1],
            s=28,
            c=colors if colored else _VEHICLE_RED,
            edgecolors="k",
            linewidths=0.4,
            zorder=3,
        )
        for i in range(log.n):
            ax.annotate(
                f"v{i}", q[s, i], xytext=(3, 3), textcoords="offset points", fontsize=6, zorder=4
            )
        for o in range(log.n_obstacles):
            center = obstacles[s, o]
            previous = drawn_at.get(o)
            # A static obstacle is drawn once, a moving one at every snapshot.
            if previous is not None and np.allclose(previous, center):
                continue
            drawn_at[o] = center
            radius = float(log.obstacle_radius_m[o])
            ax.add_patch(
                Circle(
                    (float(center[0]), float(center[1])),
                    radius,
                    facecolor=_OBSTACLE_BLUE,
                    edgecolor=_OBSTACLE_BLUE,
                    alpha=0.15,
                    zorder=1,
                )
            )
            ax.plot(center[0], center[1], "^", color=_OBSTACLE_BLUE, ms=7, zorder=3)
        ax.plot(ref[s, 0], ref[s, 1], "o", color=_OBSTACLE_BLUE, ms=6, zorder=3)
        top = np.nanmax(q[s, :, 1]) if np.any(np.isfinite(q[s, :, 1])) else ref[s, 1]
        ax.annotate(
            f"t = {log.t_s[s]:.1f} s",
            (float(np.nanmean(q[s, :, 0])), float(top)),
            xytext=(0, 10),
            textcoords="offset points",
            ha="center",
            fontsize=7,
            color="0.3",
        )
    handles = [
        Line2D(
            [], [], color=colors[0] if colored else _TRAJECTORY_GREY, lw=1.0, label="trajectories"
        ),
        Line2D(
            [],
            [],
            marker="o",
            linestyle="",
            color="0.6" if colored else _VEHICLE_RED,
            markeredgecolor="k",
            label="vehicles (snapshots)",
        ),
        Line2D([], [], color="k", linestyle="--", lw=0.8, label="proximity links"),
        Line2D([], [], color=_OBSTACLE_BLUE, linestyle=":", label="reference path"),
        Line2D([], [], marker="o", linestyle="", color=_OBSTACLE_BLUE, label="reference"),
    ]
    if log.n_obstacles:
        handles.append(
            Line2D(
                [],
                [],
                marker="^",
                linestyle="--" if colored else "",
                color=_OBSTACLE_BLUE,
                label="obstacle (disc of radius r_o)" + (", path" if colored else ""),
            )
        )
    ax.legend(handles=handles, fontsize="x-small", loc="best", framealpha=0.8)
    ax.margins(x=0.05, y=0.08)  # room for the snapshot time labels
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)


def _plot_separation_to(ax: Axes, log: FlightLog, vehicle: int) -> None:
    distances = _pair_distances(log.position_m)
    colors = _vehicle_colors(log.n)
    for j in range(log.n):
        if j != vehicle:
            ax.plot(log.t_s, distances[:, vehicle, j], color=colors[j], lw=1.0, label=f"v{j}")


def _separation_thresholds(ax: Axes, log: FlightLog) -> int:
    r_n, r_c = log.metadata_float("r_sep_m"), log.metadata_float("r_comm_m")
    _threshold(ax, r_n, f"r_n = {r_n:g} m (min. separation)" if r_n else "", "k")
    _threshold(ax, r_c, f"r_c = {r_c:g} m (comm. range)" if r_c else "", _OBSTACLE_BLUE)
    return int(r_n is not None) + int(r_c is not None)


def _plot_obstacle_distances(log: FlightLog, path: Path, title: str) -> Path:
    fig, (ax,) = _figure()
    if log.n_obstacles == 0:
        _empty(ax, "no obstacles in this run")
    else:
        distances = _obstacle_distances(log)
        colors = _vehicle_colors(log.n)
        styles = ["-", "-.", ":", (0, (5, 1))]
        for o in range(log.n_obstacles):
            for i in range(log.n):
                label = f"v{i}" if log.n_obstacles == 1 else f"v{i}–o{o}"
                ax.plot(
                    log.t_s,
                    distances[:, i, o],
                    color=colors[i],
                    linestyle=styles[o % len(styles)],
                    lw=1.0,
                    label=label,
                )
        radii = np.unique(log.obstacle_radius_m)
        for r in radii:
            _threshold(ax, float(r), f"r_o = {r:g} m", "k")
        _legend(ax, log.n * log.n_obstacles + radii.size)
    ax.set_title(title)
    ax.set_ylabel("distance to obstacle (m)")
    _time_axis(ax)
    return _save(fig, path)


def _check_log(log: FlightLog) -> None:
    if log.n_steps == 0:
        raise ValueError("the flight log has no steps")


# --------------------------------------------------------------------------- figures


def plot_flight_log(
    log: FlightLog,
    out_dir: Path,
    *,
    prefix: str = "fig",
    focus_vehicle: int = 0,
    n_snapshots: int = 5,
) -> list[Path]:
    """Write the paper's Figs. 1-5 for one run.

    Files, in order: ``{prefix}1_trajectories.png`` (x-y plane, grey paths, snapshots
    with proximity links, obstacles, reference), ``{prefix}2_separation.png``
    (distances from ``focus_vehicle`` to the others, and the minimum over all pairs,
    against r_n and r_c), ``{prefix}3_obstacle_distance.png`` (against r_o),
    ``{prefix}4_velocity.png`` (x-velocity against the reference, speed against v̄)
    and ``{prefix}5_input.png`` (x-input and input norm against ū).

    Args:
        log: The run.
        out_dir: Directory for the PNGs (created if missing).
        prefix: File-name prefix.
        focus_vehicle: Vehicle whose separations Fig. 2 shows (the paper uses v2).
        n_snapshots: Snapshots in Fig. 1.

    Returns:
        Paths of the written files.

    Raises:
        ValueError: An empty log or a focus vehicle that does not exist.
    """
    _check_log(log)
    if not 0 <= focus_vehicle < log.n:
        raise ValueError(f"focus_vehicle {focus_vehicle} outside 0..{log.n - 1}")
    out_dir = Path(out_dir)
    paths = []

    fig, (ax,) = _figure(height_in=6.0)
    snapshots = _snapshot_indices(log.n_steps, n_snapshots)
    _draw_plane(ax, log, snapshots, colored=False)
    projection = " (x–y projection)" if log.dim == 3 else ""
    ax.set_title(f"Fig. 1: flock trajectories, {len(snapshots)} snapshots{projection}")
    paths.append(_save(fig, out_dir / f"{prefix}1_trajectories.png"))

    fig, (top, bottom) = _figure(2, height_in=6.5)
    if log.n < 2:
        _empty(top, "single vehicle: no separations")
        _empty(bottom, "single vehicle: no separations")
    else:
        _plot_separation_to(top, log, focus_vehicle)
        _legend(top, log.n - 1 + _separation_thresholds(top, log))
        rows, cols = np.triu_indices(log.n, 1)
        minimum = np.min(_pair_distances(log.position_m)[:, rows, cols], axis=1)
        bottom.plot(log.t_s, minimum, color=_VEHICLE_RED, lw=1.2, label="min over all pairs")
        _legend(bottom, 1 + _separation_thresholds(bottom, log))
    top.set_title(f"Fig. 2: separation between v{focus_vehicle} and the other vehicles")
    top.set_ylabel(f"||q_v{focus_vehicle} − q_j|| (m)")
    top.grid(True, alpha=0.3)
    bottom.set_title("Minimum separation over all pairs")
    bottom.set_ylabel("min ||q_i − q_j|| (m)")
    _time_axis(bottom)
    paths.append(_save(fig, out_dir / f"{prefix}2_separation.png"))

    paths.append(
        _plot_obstacle_distances(
            log,
            out_dir / f"{prefix}3_obstacle_distance.png",
            "Fig. 3: distance of each vehicle to the obstacle",
        )
    )

    colors = _vehicle_colors(log.n)
    fig, (top, bottom) = _figure(2, height_in=6.5)
    for i in range(log.n):
        top.plot(log.t_s, log.velocity_mps[:, i, 0], color=colors[i], lw=1.0, label=f"v{i}")
        speed = np.linalg.norm(log.velocity_mps[:, i, :], axis=1)
        bottom.plot(log.t_s, speed, color=colors[i], lw=1.0, label=f"v{i}")
    top.plot(log.t_s, log.reference_velocity_mps[:, 0], "k--", lw=1.2, label="reference v_x")
    v_max = log.metadata_float("max_speed_mps")
    _threshold(bottom, v_max, f"v̄ = {v_max:g} m/s" if v_max else "", "k")
    bottom.plot(
        log.t_s,
        np.linalg.norm(log.reference_velocity_mps, axis=1),
        "--",
        color=_OBSTACLE_BLUE,
        lw=1.2,
        label="reference speed ||p_r||",
    )
    top.set_title("Fig. 4: velocities of the vehicles")
    top.set_ylabel("velocity along x (m/s)")
    top.grid(True, alpha=0.3)
    _legend(top, log.n + 1)
    bottom.set_title("Speeds against the bound v̄")
    bottom.set_ylabel("speed ||p_i|| (m/s)")
    _legend(bottom, log.n + 2)
    _time_axis(bottom)
    paths.append(_save(fig, out_dir / f"{prefix}4_velocity.png"))

    fig, (top, bottom) = _figure(2, height_in=6.5)
    for i in range(log.n):
        top.plot(log.t_s, log.input_mps2[:, i, 0], color=colors[i], lw=1.0, label=f"v{i}")
        norm = np.linalg.norm(log.input_mps2[:, i, :], axis=1)
        bottom.plot(log.t_s, norm, color=colors[i], lw=1.0, label=f"v{i}")
    u_max = log.metadata_float("max_accel_mps2")
    if u_max is not None:
        _threshold(top, u_max, f"±ū = ±{u_max:g} m/s²", "k")
        top.axhline(-u_max, linestyle="--", color="k", linewidth=1.2)
    _threshold(bottom, u_max, f"ū = {u_max:g} m/s²" if u_max else "", "k")
    top.set_title("Fig. 5: control inputs along x")
    top.set_ylabel("u_x (m/s²)")
    top.grid(True, alpha=0.3)
    _legend(top, log.n + 1)
    bottom.set_title("Input norms against the bound ū")
    bottom.set_ylabel("||u_i|| (m/s²)")
    _legend(bottom, log.n + 1)
    _time_axis(bottom)
    paths.append(_save(fig, out_dir / f"{prefix}5_input.png"))
    return paths


def plot_monte_carlo(
    curves: Mapping[str, Mapping[str, np.ndarray]],
    t_s: np.ndarray,
    out_dir: Path,
    *,
    prefix: str = "fig",
    subtitle: str | None = None,
    floors: Mapping[str, float] | None = None,
) -> list[Path]:
    """Write the paper's Figs. 6-8: Monte Carlo means per controller (and, where the
    curves have ``"min_separation_m"``, a separation figure against the ``floors``:
    label → r_n − α).

    Args:
        curves: ``{controller label: {"tracking_error": (K,), "deviation_energy": (K,),
            "edges": (K,)}}``, means over runs of e(k) (15), v(k) in m² and |E(k)|;
            a key with suffix ``"_std"`` (same shape) adds a ±1 std band.
        t_s: (K,) times in s.
        out_dir: Directory for the PNGs (created if missing).
        prefix: File-name prefix.
        subtitle: A second title line (e.g. the scenario and its ρ).

    Returns:
        Paths of ``{prefix}6_tracking_error.png``, ``{prefix}7_deviation_energy.png``,
        ``{prefix}8_edges.png`` (and ``{prefix}_separation.png``).

    Raises:
        ValueError: No controllers, a missing curve, or a curve whose shape is not (K,).
    """
    t = np.asarray(t_s, dtype=np.float64)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"t_s must be a non-empty (K,) array, got shape {t.shape}")
    if not curves:
        raise ValueError("no controller curves to plot")
    for label, series in curves.items():
        for key in MONTE_CARLO_KEYS:
            if key not in series:
                raise ValueError(f"controller {label!r} lacks the curve {key!r}")
        for key, values in series.items():
            if np.shape(values) != t.shape:
                raise ValueError(
                    f"curve {label!r}/{key!r} has shape {np.shape(values)}, expected {t.shape}"
                )
    figures = (
        ("tracking_error", "6", "Fig. 6: tracking error ē(k)", "ē(k) (m, m/s; Q = I)"),
        ("deviation_energy", "7", "Fig. 7: deviation energy v(k)", "v(k) (m²)"),
        ("edges", "8", "Fig. 8: proximity-network links |E(k)|", "|E(k)| (links)"),
    )
    colors = _vehicle_colors(len(curves))
    paths = []
    for key, number, title, ylabel in figures:
        fig, (ax,) = _figure()
        for color, (label, series) in zip(colors, curves.items(), strict=True):
            mean = np.asarray(series[key], dtype=np.float64)
            ax.plot(t, mean, color=color, lw=1.3, label=label)
            std = series.get(f"{key}_std")
            if std is not None:
                spread = np.asarray(std, dtype=np.float64)
                ax.fill_between(t, mean - spread, mean + spread, color=color, alpha=0.2, lw=0)
        ax.set_title(title if subtitle is None else f"{title}\n{subtitle}")
        ax.set_ylabel(ylabel)
        _time_axis(ax)
        _legend(ax, len(curves))
        paths.append(_save(fig, Path(out_dir) / f"{prefix}{number}_{key}.png"))
    if all("min_separation_m" in series for series in curves.values()):
        paths.append(
            _plot_monte_carlo_separation(
                curves, t, Path(out_dir) / f"{prefix}_separation.png", subtitle, floors
            )
        )
    return paths


def _plot_monte_carlo_separation(
    curves: Mapping[str, Mapping[str, np.ndarray]],
    t: np.ndarray,
    path: Path,
    subtitle: str | None,
    floors: Mapping[str, float] | None,
) -> Path:
    """The flock's smallest separation at each step: mean over runs and the worst run,
    per controller, against r_n and each controller's floor r_n − α."""
    fig, (ax,) = _figure()
    colors = _vehicle_colors(len(curves))
    for color, (label, series) in zip(colors, curves.items(), strict=True):
        ax.plot(t, np.asarray(series["min_separation_m"]), color=color, lw=1.3, label=label)
        worst = series.get("min_separation_m_min")
        if worst is not None:
            ax.plot(t, np.asarray(worst), color=color, lw=0.9, ls=":")
    by_floor: dict[float, list[str]] = {}
    for label, floor in (floors or {}).items():
        by_floor.setdefault(round(float(floor), 3), []).append(label)
    for floor, labels in sorted(by_floor.items(), reverse=True):
        ax.axhline(floor, color="0.35", lw=0.8, ls="--")
        ax.annotate(
            f"{floor:.2f} m: {', '.join(labels)}",
            (t[0], floor),
            fontsize=7,
            ha="left",
            va="bottom",
            color="0.35",
        )
    title = "Smallest separation of the flock: mean over runs (solid), worst run (dotted)"
    ax.set_title(title if subtitle is None else f"{title}\n{subtitle}")
    ax.set_ylabel("min_ij ||q_i − q_j|| (m)")
    _time_axis(ax)
    _legend(ax, len(curves))
    return _save(fig, path)


SCALING_KEYS: Final = ("n", "horizon", "per_vehicle_ms", "mean_admm_iterations")
"""Fields every row of :func:`plot_scaling` has (``bench_dmpc.py --scaling`` rows)."""


def plot_scaling(
    rows: Sequence[Mapping[str, object]], path: Path, *, subtitle: str | None = None
) -> Path:
    """Write the scaling figure: cost per vehicle and ADMM iterations against n.

    Top: median step / n per horizon H (solid) and, where the rows have it, the cost
    per vehicle and ADMM iteration (dashed). Bottom: ADMM iterations per step per H,
    with the proximity network's hop diameter (black) where the rows have it.

    Args:
        rows: One mapping per (n, H) case with at least :data:`SCALING_KEYS`, and
            optionally ``per_vehicle_iteration_ms``, ``mean_hop_diameter`` and
            ``max_iterations`` (the cap, drawn dotted).
        path: The PNG to write (its directory is created if missing).
        subtitle: A second title line (e.g. which steps were timed).

    Raises:
        ValueError: No rows, a row without one of :data:`SCALING_KEYS`, or a
            non-finite value.
    """
    if not rows:
        raise ValueError("no scaling rows to plot")
    for i, row in enumerate(rows):
        for key in SCALING_KEYS:
            if key not in row:
                raise ValueError(f"scaling row {i} lacks {key!r}")
            if not np.isfinite(float(row[key])):  # type: ignore[arg-type]
                raise ValueError(f"scaling row {i}: {key} = {row[key]!r} is not finite")

    def field(row: Mapping[str, object], key: str) -> float:
        value = row.get(key)
        return float(value) if value is not None else float("nan")  # type: ignore[arg-type]

    horizons = sorted({int(field(r, "horizon")) for r in rows})
    colors = _vehicle_colors(len(horizons))
    fig, (cost, iters) = _figure(2, height_in=7.0)
    for color, h in zip(colors, horizons, strict=True):
        mine = sorted(
            (r for r in rows if int(field(r, "horizon")) == h), key=lambda r: field(r, "n")
        )
        n = [field(r, "n") for r in mine]
        cost.plot(
            n, [field(r, "per_vehicle_ms") for r in mine], "o-", color=color, label=f"H = {h}"
        )
        per_iter = [field(r, "per_vehicle_iteration_ms") for r in mine]
        if np.isfinite(per_iter).any():
            cost.plot(n, per_iter, "s--", color=color, ms=4, label=f"H = {h}, per iteration")
        iters.plot(
            n, [field(r, "mean_admm_iterations") for r in mine], "o-", color=color, label=f"H = {h}"
        )
    first_h = [r for r in rows if int(field(r, "horizon")) == horizons[0]]
    first_h.sort(key=lambda r: field(r, "n"))
    diameter = [field(r, "mean_hop_diameter") for r in first_h]
    if np.isfinite(diameter).any():
        iters.plot([field(r, "n") for r in first_h], diameter, "k^-", label="hop diameter of (4)")
    caps = {field(r, "max_iterations") for r in rows}
    for cap in sorted(c for c in caps if np.isfinite(c)):
        iters.axhline(cap, color="0.5", ls=":", lw=1.0, label=f"cap {cap:g}")
    title = "Per-vehicle cost against flock size (constant density)"
    cost.set_title(title if subtitle is None else f"{title}\n{subtitle}")
    cost.set_ylabel("per vehicle (ms)")
    iters.set_ylabel("ADMM iterations / hops")
    iters.set_xlabel("vehicles n")
    ns = sorted({int(field(r, "n")) for r in rows})
    for ax in (cost, iters):
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(ns, [str(v) for v in ns])
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small")
    cost.set_ylim(bottom=0)
    iters.set_ylim(bottom=0)
    return _save(fig, Path(path))


def plot_experiment(
    log: FlightLog, out_dir: Path, *, prefix: str = "fig", n_snapshots: int = 4
) -> list[Path]:
    """Write the paper's Figs. 11-14 for an experiment (or any run with obstacles).

    Files, in order: ``{prefix}11_trajectories.png`` (colored paths, obstacle path
    dashed blue, links at the snapshots), ``{prefix}12_tracking_error.png`` (e(k) of
    (15), see :func:`tracking_error`), ``{prefix}13_separation.png`` (every pair
    against r_c and r_n) and ``{prefix}14_obstacle_distance.png`` (against r_o).

    Args:
        log: The run.
        out_dir: Directory for the PNGs (created if missing).
        prefix: File-name prefix.
        n_snapshots: Snapshots with proximity links in Fig. 11.

    Returns:
        Paths of the written files.

    Raises:
        ValueError: An empty log.
    """
    _check_log(log)
    out_dir = Path(out_dir)
    paths = []

    fig, (ax,) = _figure(height_in=6.0)
    _draw_plane(ax, log, _snapshot_indices(log.n_steps, n_snapshots), colored=True)
    ax.set_title("Fig. 11: trajectories of the vehicles and the obstacle")
    paths.append(_save(fig, out_dir / f"{prefix}11_trajectories.png"))

    fig, (ax,) = _figure()
    ax.plot(log.t_s, tracking_error(log), color=_VEHICLE_RED, lw=1.3, label="e(k)")
    ax.set_title("Fig. 12: tracking error e(k) = (1/n) Σ ||x_i − x_r||, Q = I")
    ax.set_ylabel("e(k) (m, m/s)")
    _time_axis(ax)
    _legend(ax, 1)
    paths.append(_save(fig, out_dir / f"{prefix}12_tracking_error.png"))

    fig, (ax,) = _figure()
    if log.n < 2:
        _empty(ax, "single vehicle: no separations")
    else:
        distances = _pair_distances(log.position_m)
        rows, cols = np.triu_indices(log.n, 1)
        many = rows.size > 10
        colors = _vehicle_colors(rows.size)
        for c, (i, j) in enumerate(zip(rows.tolist(), cols.tolist(), strict=True)):
            ax.plot(
                log.t_s,
                distances[:, i, j],
                color=colors[c],
                lw=0.8 if many else 1.0,
                label=None if many else f"v{i}–v{j}",
            )
        thresholds = _separation_thresholds(ax, log)
        _legend(ax, thresholds + (0 if many else rows.size))
    ax.set_title("Fig. 13: separation between the vehicles")
    ax.set_ylabel("||q_i − q_j|| (m)")
    _time_axis(ax)
    paths.append(_save(fig, out_dir / f"{prefix}13_separation.png"))

    paths.append(
        _plot_obstacle_distances(
            log,
            out_dir / f"{prefix}14_obstacle_distance.png",
            "Fig. 14: distance of each vehicle to the obstacle",
        )
    )
    return paths
