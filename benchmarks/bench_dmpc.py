"""Time per control step of the flock controllers: the paper's shape, and scaling.

Run by hand, one at a time (the numbers are wall times of a single thread):

    python benchmarks/bench_dmpc.py --steps 300                      # the paper scenario
    python benchmarks/bench_dmpc.py --scaling                        # n x H, DMPC only
    python benchmarks/bench_dmpc.py --steps 40 --n 10 25 --horizon 10 15 --repeat 3
    python benchmarks/bench_dmpc.py --scaling --stop local           # (12) per neighbourhood
    python benchmarks/bench_dmpc.py --scaling --steps 250 --skip 200  # the formed flock

Every case is the paper scenario (``sim/scenarios/paper.toml``: its seed, ρ, ε, cap of
ten ADMM iterations) with n vehicles placed at the paper's density: uniform in a
square of half-width 10 m·sqrt(n/10), pairwise >= r_n apart, so the area per vehicle
is the paper's 40 m² for every n. "Step" is one call of the controller for the whole
flock; "solver share" is the part of it inside ``QpWorkspace.solve`` (the exact
constraint-generation solve: DAQP plus the row checks around it, as
``ControlStats.solver_ms`` counts it); "DAQP share" only the calls into DAQP itself
(setup, update, solve), timed through a thin proxy around ``daqp.Model`` (about a
microsecond per call). ``--skip K`` flies K steps before the timed ones (the flock forms
in them) and reports only the steps after. "Hops" is the hop diameter of the proximity
network (4) over the timed steps: consensus (23) crosses one hop per ADMM iteration.
Prints a table and writes JSON into benchmarks/results/; ``--scaling`` also draws the
figure (PNG, next to the JSON).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy loads its BLAS

import argparse
import json
import platform
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import daqp
import numpy as np
from _flight import cpu_model

from groundstation.control.factory import make_controller
from groundstation.control.graph import hop_diameter
from groundstation.control.metrics import summarize
from groundstation.control.params import StopRule
from groundstation.plots import plot_scaling
from sim.runner import run_scenario
from sim.scenario import Scenario, load_builtin, scenario_from_mapping

RESULTS = Path(__file__).parent / "results"
SCALING_N = (10, 25, 50, 100)
SCALING_H = (10, 15, 25)
PAPER_SPREAD_M = 10.0  # half-width of the paper's start square for n = 10
PAPER_N = 10


def scenario_for(
    n: int, horizon: int, steps: int, seed: int | None = None, base_name: str = "paper"
) -> Scenario:
    """The paper scenario (or ``base_name``, e.g. ``"paper-3d"``) with n vehicles at the
    paper's density and horizon H."""
    base = load_builtin(base_name)
    raw = json.loads(json.dumps(base._raw or {}))
    raw["scenario"] = {
        "name": f"paper-n{n}-H{horizon}",
        "steps": steps,
        "seed": raw["scenario"]["seed"] if seed is None else seed,
    }
    raw["flock"]["horizon"] = horizon
    spread = PAPER_SPREAD_M * float(np.sqrt(n / PAPER_N))  # constant vehicles per area
    center = [0.0] * int(raw["flock"].get("dim", 2))
    raw["vehicles"] = {"random": {"count": n, "center_m": center, "spread_m": spread}}
    return scenario_from_mapping(raw, f"<bench n={n} H={horizon}>")


class _TimedModel:
    """``daqp.Model`` that adds the wall time of its calls to a shared counter."""

    total_s = 0.0
    _model_class: Any = None

    def __init__(self) -> None:
        self._model = self._model_class()

    @property
    def settings(self) -> Any:
        return self._model.settings

    @settings.setter
    def settings(self, value: Any) -> None:
        self._model.settings = value

    def _timed(self, name: str, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return getattr(self._model, name)(*args, **kwargs)
        finally:
            _TimedModel.total_s += time.perf_counter() - start

    def setup(self, *args: Any, **kwargs: Any) -> Any:
        return self._timed("setup", *args, **kwargs)

    def update(self, *args: Any, **kwargs: Any) -> Any:
        return self._timed("update", *args, **kwargs)

    def solve(self, *args: Any, **kwargs: Any) -> Any:
        return self._timed("solve", *args, **kwargs)


@contextmanager
def daqp_timer() -> Iterator[type[_TimedModel]]:
    """Route ``daqp.Model`` through :class:`_TimedModel` while the block runs."""
    original = daqp.Model
    _TimedModel._model_class = original
    _TimedModel.total_s = 0.0
    daqp.Model = _TimedModel
    try:
        yield _TimedModel
    finally:
        daqp.Model = original


def run_case(
    name: str,
    sc: Scenario,
    epsilon: float | None = None,
    stop: StopRule | None = None,
    skip: int = 0,
    rho: float | None = None,
    safety_filter: bool | None = None,
) -> dict[str, Any]:
    """One closed-loop run of controller ``name`` on ``sc`` and its timing figures.

    ``epsilon`` overrides the ADMM stop criterion (12); 0 runs every step to the cap.
    ``stop`` overrides where (12) is checked (``"local"`` or ``"global"``). The timing,
    iteration and neighbour figures and ``timed_*``/``final_tracking_error`` are of the
    steps from ``skip`` on; ``daqp_share``, ``fallbacks`` and ``min_separation_m`` of
    the whole run.
    """
    n = sc.initial_state.n
    admm = sc.admm if epsilon is None else replace(sc.admm, epsilon=epsilon)
    if stop is not None:
        admm = replace(admm, stop=stop)
    if rho is not None:
        admm = replace(admm, rho=rho)
    if safety_filter is not None:
        admm = replace(admm, safety_filter=safety_filter)
    ctrl = make_controller(name, sc.flock, admm, n)
    with daqp_timer() as timer:
        t0 = time.perf_counter()
        res = run_scenario(sc, ctrl)
        wall = time.perf_counter() - t0
        daqp_ms = 1e3 * timer.total_s
    if not 0 <= skip < len(res.records):
        raise SystemExit(f"--skip {skip} leaves no step of {len(res.records)}")
    timed = res.records[skip:]
    all_comp = np.array([r.stats.compute_ms for r in res.records])
    comp = np.array([r.stats.compute_ms for r in timed])
    solver = np.array([r.stats.solver_ms for r in timed])
    iters = np.array([r.stats.iterations for r in timed])
    vehicle_iters = np.array([r.stats.mean_vehicle_iterations for r in timed])
    degree = np.array([2.0 * len(r.edges) / n for r in timed])
    hops = np.array([hop_diameter(r.position_m, sc.flock.r_comm_m) for r in timed])
    tail = summarize(list(timed), sc.flock)
    return {
        "controller": name,
        "n": n,
        "horizon": sc.flock.horizon,
        "steps": len(res.records),
        "skipped_steps": skip,
        "median_step_ms": float(np.median(comp)),
        "p95_step_ms": float(np.percentile(comp, 95)),
        "per_vehicle_ms": float(np.median(comp) / n),
        "per_vehicle_iteration_ms": float(np.median(comp / iters) / n),
        "solver_share": float(solver.sum() / max(comp.sum(), 1e-9)),
        "daqp_share": float(daqp_ms / max(all_comp.sum(), 1e-9)),
        "mean_admm_iterations": float(iters.mean()),
        "mean_vehicle_iterations": float(vehicle_iters.mean()),
        "stop": admm.stop,
        "mean_neighbours": float(degree.mean()),
        "mean_hop_diameter": float(hops.mean()),
        "max_iterations": admm.max_iterations,
        "epsilon": admm.epsilon,
        "rho": admm.rho,
        "safety_filter": admm.safety_filter,
        "dim": sc.flock.dim,
        "fallbacks": int(sum(r.stats.fallbacks for r in res.records)),
        "min_separation_m": float(res.metrics.min_separation_m),
        "timed_min_separation_m": float(tail.min_separation_m),
        "final_tracking_error": float(tail.final_tracking_error),
        "wall_s": wall,
    }


def _median_of(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run with the median median-step of repeated runs, with every run's medians."""
    ordered = sorted(runs, key=lambda r: r["median_step_ms"])
    row = dict(ordered[len(ordered) // 2])
    row["repeats"] = len(runs)
    row["median_step_ms_runs"] = [r["median_step_ms"] for r in runs]
    return row


def _print_row(row: dict[str, Any]) -> None:
    print(
        f"{row['controller']:13s} n={row['n']:4d} H={row['horizon']:3d}  "
        f"median {row['median_step_ms']:8.1f} ms  p95 {row['p95_step_ms']:8.1f}  "
        f"per vehicle {row['per_vehicle_ms']:6.2f} ms ({row['per_vehicle_iteration_ms']:.3f}"
        f"/iteration)  solver {100 * row['solver_share']:4.1f} %  "
        f"DAQP {100 * row['daqp_share']:4.1f} %  iterations {row['mean_admm_iterations']:.2f}"
        f" (per vehicle {row['mean_vehicle_iterations']:.2f}, stop {row['stop']})"
        f"  neighbours {row['mean_neighbours']:.2f}  hops {row['mean_hop_diameter']:.1f}",
        flush=True,
    )


def markdown(rows: list[dict[str, Any]]) -> str:
    """The rows as the table of docs/benchmarks.md."""
    lines = [
        "| controller | n | H | median step [ms] | p95 [ms] | per vehicle [ms] "
        "| per vehicle and iteration [ms] | solver share | DAQP share "
        "| ADMM iterations | per vehicle | neighbours | hop diameter |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        share = "—" if r["controller"] == "olfati-saber" else f"{100 * r['solver_share']:.0f} %"
        daqp_share = "—" if r["controller"] == "olfati-saber" else f"{100 * r['daqp_share']:.0f} %"
        lines.append(
            f"| {r['controller']} | {r['n']} | {r['horizon']} | {r['median_step_ms']:.1f} "
            f"| {r['p95_step_ms']:.1f} | {r['per_vehicle_ms']:.2f} "
            f"| {r['per_vehicle_iteration_ms']:.3f} | {share} | {daqp_share} "
            f"| {r['mean_admm_iterations']:.2f} | {r['mean_vehicle_iterations']:.2f} "
            f"| {r['mean_neighbours']:.2f} | {r['mean_hop_diameter']:.1f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=None, help="samples per run (300; 15 scaling)")
    ap.add_argument("--n", type=int, nargs="+", default=None)
    ap.add_argument("--horizon", type=int, nargs="+", default=None)
    ap.add_argument("--controllers", nargs="+", default=None)
    ap.add_argument("--seed", type=int, default=None, help="placement seed (paper's: 1)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per case; the median is kept")
    ap.add_argument(
        "--epsilon", type=float, default=None, help="ADMM ε of (12); 0: every step to the cap"
    )
    ap.add_argument(
        "--scaling",
        action="store_true",
        help=f"n in {SCALING_N}, H in {SCALING_H}, DMPC, 15 steps (defaults)",
    )
    ap.add_argument(
        "--stop", choices=["local", "global"], default=None, help="where (12) is checked"
    )
    ap.add_argument(
        "--skip", type=int, default=0, help="untimed steps first (the flock forms in them)"
    )
    ap.add_argument("--scenario", default="paper", help="built-in base scenario (paper-3d: 3-D)")
    ap.add_argument("--rho", type=float, default=None, help="override the ADMM penalty ρ")
    ap.add_argument(
        "--no-safety-filter",
        action="store_true",
        help="the paper's controller alone (admm.safety_filter = false)",
    )
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.scaling:
        ns = args.n or list(SCALING_N)
        hs = args.horizon or list(SCALING_H)
        controllers = args.controllers or ["dmpc"]
        steps = args.steps or 15
        suffix = "" if args.stop in (None, "global") else f"_{args.stop}"
        suffix += f"_from{args.skip}" if args.skip else ""
        out = args.out or RESULTS / f"bench_scaling{suffix}.json"
    else:
        ns = args.n or [PAPER_N]
        hs = args.horizon or [15]
        controllers = args.controllers or ["dmpc", "centralized", "olfati-saber"]
        steps = args.steps or 300
        out = args.out or RESULTS / "bench_dmpc.json"
    rows = []
    for n in ns:
        for h in hs:
            sc = scenario_for(n, h, steps, args.seed, args.scenario)
            for name in controllers:
                row = _median_of(
                    [
                        run_case(
                            name,
                            sc,
                            args.epsilon,
                            args.stop,
                            args.skip,
                            args.rho,
                            False if args.no_safety_filter else None,
                        )
                        for _ in range(args.repeat)
                    ]
                )
                rows.append(row)
                _print_row(row)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "machine": platform.platform(),
        "processor": platform.processor(),
        "cpu_model": cpu_model(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "load_average": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(markdown(rows))
    print(f"wrote {out}")
    if args.scaling:
        timed = f"steps {args.skip}-{steps - 1}" if args.skip else f"first {steps} steps"
        stop = args.stop or "global"
        figure = plot_scaling(
            rows, out.with_suffix(".png"), subtitle=f"{timed}, stop {stop}, {cpu_model()}"
        )
        print(f"wrote {figure}")


if __name__ == "__main__":
    main()
