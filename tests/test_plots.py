"""Paper figures drawn from flight logs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from groundstation.control.params import FlockParams
from groundstation.control.types import ControlStats, Obstacle, Reference, StepRecord
from groundstation.log.mcap_log import FlightLog, flight_log_from_records, run_metadata
from groundstation.plots import (
    plot_experiment,
    plot_flight_log,
    plot_monte_carlo,
    plot_scaling,
    tracking_error,
)


def flock_log(n: int = 4, dim: int = 2, steps: int = 40, obstacles: int = 1) -> FlightLog:
    """A flock drifting along the reference past a moving obstacle."""
    rng = np.random.default_rng(3)
    offsets = rng.uniform(-6.0, 6.0, size=(n, dim))
    direction = np.ones(dim) / np.sqrt(dim)
    records = []
    for k in range(steps):
        t_s = 0.5 * k
        reference = Reference(t_s * direction, direction)
        position = reference.position_m + offsets + rng.normal(scale=0.2, size=(n, dim))
        distances = np.linalg.norm(position[:, None] - position[None], axis=-1)
        records.append(
            StepRecord(
                k=k,
                t_s=t_s,
                position_m=position,
                velocity_mps=direction + rng.normal(scale=0.1, size=(n, dim)),
                input_mps2=rng.uniform(-1.0, 1.0, size=(n, dim)),
                reference=reference,
                obstacles=tuple(
                    Obstacle(np.full(dim, 15.0) - 0.2 * t_s, np.full(dim, -0.2), 5.0)
                    for _ in range(obstacles)
                ),
                edges=tuple(
                    (i, j) for i in range(n) for j in range(i + 1, n) if distances[i, j] < 7.0
                ),
                stats=ControlStats(),
                fallback_mask=np.zeros(n, dtype=bool),
            )
        )
    return flight_log_from_records(
        records, run_metadata(scenario="plots", controller="test", flock=FlockParams(), n=n)
    )


def assert_pngs(paths: list[Path], out_dir: Path, names: list[str]) -> None:
    from matplotlib.image import imread

    assert paths == [out_dir / name for name in names]
    for path in paths:
        assert path.stat().st_size > 0
        image = imread(path)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
        # Something was drawn: the image is not one flat color.
        assert float(np.ptp(image[..., :3])) > 0.5


FIGURES_1_TO_5 = [
    "1_trajectories.png",
    "2_separation.png",
    "3_obstacle_distance.png",
    "4_velocity.png",
    "5_input.png",
]


@pytest.mark.parametrize(
    ("dim", "obstacles", "prefix"),
    [(2, 1, "fig"), (3, 0, "run7_fig")],
    ids=["2d", "3d-no-obstacle"],
)
def test_plot_flight_log_writes_figures_1_to_5(
    tmp_path: Path, dim: int, obstacles: int, prefix: str
) -> None:
    log = flock_log(dim=dim, obstacles=obstacles)
    if prefix == "fig":  # the default
        paths = plot_flight_log(log, tmp_path / "out")
    else:
        paths = plot_flight_log(log, tmp_path / "out", prefix=prefix)
    assert_pngs(paths, tmp_path / "out", [prefix + name for name in FIGURES_1_TO_5])


def test_plot_flight_log_refuses_a_missing_focus_vehicle(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="focus_vehicle"):
        plot_flight_log(flock_log(n=3), tmp_path, focus_vehicle=3)


def test_plot_experiment_writes_figures_11_to_14(tmp_path: Path) -> None:
    paths = plot_experiment(flock_log(), tmp_path)
    assert_pngs(
        paths,
        tmp_path,
        [
            "fig11_trajectories.png",
            "fig12_tracking_error.png",
            "fig13_separation.png",
            "fig14_obstacle_distance.png",
        ],
    )


def test_plot_monte_carlo_writes_figures_6_to_8(tmp_path: Path) -> None:
    t_s = np.arange(50) * 0.1
    decay = np.exp(-t_s)
    curves = {
        "DMPC ε = 0.1": {
            "tracking_error": 3.0 + 10.0 * decay,
            "tracking_error_std": 0.5 * decay,
            "deviation_energy": 4.0 * decay,
            "deviation_energy_std": 0.2 * decay,
            "edges": 12.0 - 4.0 * decay,
            "edges_std": np.ones(50),
        },
        "central MPC": {
            "tracking_error": 3.0 + 8.0 * decay,
            "deviation_energy": 3.0 * decay,
            "edges": 12.0 - 5.0 * decay,
        },
    }
    paths = plot_monte_carlo(curves, t_s, tmp_path)
    assert_pngs(
        paths, tmp_path, ["fig6_tracking_error.png", "fig7_deviation_energy.png", "fig8_edges.png"]
    )


def test_plot_monte_carlo_refuses_malformed_curves(tmp_path: Path) -> None:
    t_s = np.arange(10.0)
    good = {"tracking_error": t_s, "deviation_energy": t_s, "edges": t_s}
    with pytest.raises(ValueError, match="lacks the curve 'edges'"):
        plot_monte_carlo({"a": {"tracking_error": t_s, "deviation_energy": t_s}}, t_s, tmp_path)
    with pytest.raises(ValueError, match="shape"):
        plot_monte_carlo({"a": {**good, "edges_std": np.ones(9)}}, t_s, tmp_path)
    with pytest.raises(ValueError, match="no controller"):
        plot_monte_carlo({}, t_s, tmp_path)
    assert not list(tmp_path.iterdir())


def _scaling_rows() -> list[dict[str, float]]:
    rows = []
    for h in (10, 15):
        for n, its, hops in ((10, 1.0, 3.0), (25, 3.0, 6.0), (50, 7.9, 8.0), (100, 10.0, 12.0)):
            rows.append(
                {
                    "n": n,
                    "horizon": h,
                    "per_vehicle_ms": 0.07 * h * its,
                    "per_vehicle_iteration_ms": 0.07 * h,
                    "mean_admm_iterations": its,
                    "mean_hop_diameter": hops,
                    "max_iterations": 10,
                }
            )
    return rows


def test_plot_scaling_writes_one_figure(tmp_path: Path) -> None:
    path = plot_scaling(_scaling_rows(), tmp_path / "sub" / "scaling.png", subtitle="steps 200-249")
    assert_pngs([path], tmp_path / "sub", ["scaling.png"])
    # Rows without the optional fields (the older JSON files) plot too.
    bare = [
        {k: r[k] for k in ("n", "horizon", "per_vehicle_ms", "mean_admm_iterations")}
        for r in _scaling_rows()
    ]
    assert plot_scaling(bare, tmp_path / "bare.png").stat().st_size > 0


def test_plot_scaling_refuses_malformed_rows(tmp_path: Path) -> None:
    rows = _scaling_rows()
    del rows[3]["per_vehicle_ms"]
    with pytest.raises(ValueError, match="row 3 lacks 'per_vehicle_ms'"):
        plot_scaling(rows, tmp_path / "a.png")
    rows = _scaling_rows()
    rows[0]["mean_admm_iterations"] = float("nan")
    with pytest.raises(ValueError, match="not finite"):
        plot_scaling(rows, tmp_path / "b.png")
    with pytest.raises(ValueError, match="no scaling rows"):
        plot_scaling([], tmp_path / "c.png")
    assert not list(tmp_path.iterdir())


def test_tracking_error_is_equation_15_with_identity_weight() -> None:
    # Two vehicles, reference at rest at the origin: ||[3, 4, 0, 0]|| = 5 and
    # ||[0, 0, 0, 2]|| = 2, so e = (5 + 2) / 2.
    record = StepRecord(
        k=0,
        t_s=0.0,
        position_m=np.array([[3.0, 4.0], [0.0, 0.0]]),
        velocity_mps=np.array([[0.0, 0.0], [0.0, 2.0]]),
        input_mps2=np.zeros((2, 2)),
        reference=Reference(np.zeros(2), np.zeros(2)),
        obstacles=(),
        edges=(),
        stats=ControlStats(),
        fallback_mask=np.zeros(2, dtype=bool),
    )
    np.testing.assert_allclose(tracking_error(flight_log_from_records([record])), [3.5])


def test_importing_plots_leaves_matplotlib_unloaded() -> None:
    code = (
        "import sys, groundstation.plots, groundstation.log.mcap_log;"
        "print(any(m == 'matplotlib' or m.startswith('matplotlib.') for m in sys.modules))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == "False"
