"""Monte Carlo comparison of the controllers (paper Sec. VI-B, Figs. 6-8)."""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from groundstation.control.factory import make_controller
from groundstation.control.metrics import time_series
from groundstation.control.model import DoubleIntegrator, lemma1_bounds
from sim.runner import run_scenario
from sim.scenario import Scenario, with_overrides

SERIES = ("tracking_error", "deviation_energy", "edges", "min_separation_m")


@dataclass(frozen=True, slots=True)
class Case:
    """One controller configuration of the study.

    Attributes:
        label: Legend label, e.g. ``"DMPC ε=0.1"``.
        controller: Controller name for :func:`make_controller`.
        epsilon: ADMM residual bound (DMPC only).
    """

    label: str
    controller: str
    epsilon: float | None = None


@dataclass(frozen=True, slots=True)
class RunSummary:
    """Scalar outcome of one run of one case (a row of the CSV)."""

    label: str
    controller: str
    epsilon: float | None
    seed: int
    steps: int
    min_separation_m: float
    separation_violations: int
    min_obstacle_clearance_m: float
    tail_tracking_error: float
    mean_deviation_energy: float
    mean_edges: float
    mean_iterations: float
    mean_vehicle_iterations: float
    total_fallbacks: int
    median_compute_ms: float
    floor_m: float = 0.0
    safety_kept: int = 0
    safety_changed: int = 0
    safety_relaxed: int = 0
    min_separation_bound_m: float = float("inf")


def paper_cases(epsilons: Sequence[float] = (0.1, 0.5, 1.0)) -> tuple[Case, ...]:
    """DMPC at each ε, centralized MPC and Olfati-Saber, as in Figs. 6-8."""
    dmpc = tuple(Case(f"DMPC ε={e:g}", "dmpc", e) for e in epsilons)
    return (*dmpc, Case("Centralized MPC", "centralized"), Case("Olfati-Saber", "olfati-saber"))


def run_case(scenario: Scenario, case: Case, seed: int, steps: int) -> tuple[RunSummary, dict]:
    """One run: the scenario re-sampled with ``seed`` under ``case``'s controller."""
    sc = with_overrides(scenario, seed=seed, steps=steps, epsilon=case.epsilon)
    ctrl = make_controller(case.controller, sc.flock, sc.admm, sc.initial_state.n)
    result = run_scenario(sc, ctrl)
    alpha = lemma1_bounds(DoubleIntegrator(sc.flock.dim, sc.flock.sample_time_s), sc.admm.epsilon)
    series = time_series(result.records, sc.flock)
    met = result.metrics
    floor = sc.flock.r_sep_m - (alpha.alpha_m if case.controller == "dmpc" else 0.0) - 1e-6
    violations = int(np.count_nonzero(series["min_separation_m"] < floor))
    summary = RunSummary(
        label=case.label,
        controller=case.controller,
        epsilon=case.epsilon,
        seed=seed,
        steps=steps,
        min_separation_m=met.min_separation_m,
        separation_violations=violations,
        min_obstacle_clearance_m=met.min_obstacle_clearance_m,
        tail_tracking_error=met.tail_tracking_error,
        mean_deviation_energy=met.mean_deviation_energy,
        mean_edges=met.mean_edges,
        mean_iterations=met.mean_iterations,
        mean_vehicle_iterations=met.mean_vehicle_iterations,
        total_fallbacks=met.total_fallbacks,
        median_compute_ms=met.median_compute_ms,
        floor_m=floor + 1e-6,
        safety_kept=sum(r.stats.kept for r in result.records),
        safety_changed=sum(r.stats.filtered - r.stats.kept for r in result.records),
        safety_relaxed=sum(r.stats.relaxed for r in result.records),
        min_separation_bound_m=min(r.stats.separation_bound_m for r in result.records),
    )
    return summary, {key: np.asarray(series[key]) for key in (*SERIES, "t_s")}


def _job(args: tuple[Scenario, Case, int, int]) -> tuple[RunSummary, dict]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return run_case(*args)


def monte_carlo(
    scenario: Scenario,
    cases: Sequence[Case],
    runs: int,
    steps: int,
    *,
    jobs: int = 1,
    first_seed: int = 0,
    progress: Callable[[RunSummary], None] | None = None,
) -> tuple[list[RunSummary], dict[str, dict[str, np.ndarray]], np.ndarray]:
    """Run every case ``runs`` times (seeds first_seed..), the same seeds for every case.

    Returns:
        (per-run summaries, mean/std curves per case label, time axis in s).
    """
    jobs_list = [(scenario, c, first_seed + r, steps) for c in cases for r in range(runs)]
    summaries: list[RunSummary] = []
    collected: dict[str, list[dict]] = {c.label: [] for c in cases}
    if jobs <= 1:
        results = (run_case(*j) for j in jobs_list)
        for summary, series in results:
            summaries.append(summary)
            collected[summary.label].append(series)
            if progress:
                progress(summary)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(_job, j) for j in jobs_list]
            for fut in as_completed(futures):
                summary, series = fut.result()
                summaries.append(summary)
                collected[summary.label].append(series)
                if progress:
                    progress(summary)
    curves: dict[str, dict[str, np.ndarray]] = {}
    t_s = np.zeros(0)
    for label, runs_series in collected.items():
        if not runs_series:
            continue
        t_s = runs_series[0]["t_s"]
        curves[label] = {}
        for key in SERIES:
            stack = np.vstack([s[key] for s in runs_series])
            curves[label][key] = stack.mean(axis=0)
            curves[label][f"{key}_std"] = stack.std(axis=0)
        # The separation figure shows the worst run at each step, not only the mean.
        stack = np.vstack([s["min_separation_m"] for s in runs_series])
        curves[label]["min_separation_m_min"] = stack.min(axis=0)
    summaries.sort(key=lambda s: (s.label, s.seed))
    return summaries, curves, t_s


def write_summary(
    summaries: Sequence[RunSummary],
    curves: dict[str, dict[str, np.ndarray]],
    t_s: np.ndarray,
    path: Path,
    scenario: Scenario | None = None,
) -> Path:
    """Write per-run rows as CSV (``.csv``) or everything as JSON (any other suffix).

    The JSON also names ``scenario`` and its ADMM settings (ε is per case), so a
    summary says which ρ, iteration cap and stop rule produced it.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".csv":
        with path.open("w", newline="") as f:
            fields = list(RunSummary.__dataclass_fields__)
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            for s in summaries:
                writer.writerow(asdict(s))
        return path
    doc: dict[str, object] = {}
    if scenario is not None:
        doc["scenario"] = {
            "name": scenario.name,
            "source": scenario.source,
            "admm": asdict(scenario.admm),
        }
    doc |= {
        "runs": [asdict(s) for s in summaries],
        "t_s": t_s.tolist(),
        "curves": {lab: {k: v.tolist() for k, v in c.items()} for lab, c in curves.items()},
    }
    path.write_text(json.dumps(doc, indent=1))
    return path
