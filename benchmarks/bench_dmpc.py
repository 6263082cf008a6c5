"""Time per control step of the flock controllers on the paper scenario, and scaling.

Run by hand:  python benchmarks/bench_dmpc.py [--steps 30] [--n 10 25] [--horizon 15]
Prints a table and writes benchmarks/results/bench_dmpc.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

from groundstation.control.factory import make_controller
from sim.runner import run_scenario
from sim.scenario import load_builtin, scenario_from_mapping


def scenario_for(n: int, horizon: int, steps: int, seed: int = 0):  # type: ignore[no-untyped-def]
    """The paper scenario at constant density: spread grows with sqrt(n)."""
    base = load_builtin("paper")
    raw = dict(base._raw or {})
    raw = json.loads(json.dumps(raw))
    raw["scenario"] = {"name": f"paper-n{n}-H{horizon}", "steps": steps, "seed": seed}
    raw["flock"]["horizon"] = horizon
    raw["vehicles"] = {
        "random": {"count": n, "center_m": [0.0, 0.0], "spread_m": 10.0 * float(np.sqrt(n / 10))}
    }
    return scenario_from_mapping(raw, f"<bench n={n} H={horizon}>")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--n", type=int, nargs="+", default=[10])
    ap.add_argument("--horizon", type=int, nargs="+", default=[15])
    ap.add_argument("--controllers", nargs="+", default=["dmpc", "centralized", "olfati-saber"])
    ap.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "bench_dmpc.json"
    )
    args = ap.parse_args()
    rows = []
    for n in args.n:
        for h in args.horizon:
            sc = scenario_for(n, h, args.steps)
            for name in args.controllers:
                ctrl = make_controller(name, sc.flock, replace(sc.admm), n)
                t0 = time.perf_counter()
                res = run_scenario(sc, ctrl)
                wall = time.perf_counter() - t0
                comp = np.array([r.stats.compute_ms for r in res.records])
                solver = np.array([r.stats.solver_ms for r in res.records])
                it = np.array([r.stats.iterations for r in res.records])
                row = {
                    "controller": name,
                    "n": n,
                    "horizon": h,
                    "steps": args.steps,
                    "median_step_ms": float(np.median(comp)),
                    "p95_step_ms": float(np.percentile(comp, 95)),
                    "per_vehicle_ms": float(np.median(comp) / n),
                    "solver_share": float(solver.sum() / max(comp.sum(), 1e-9)),
                    "mean_admm_iterations": float(it.mean()),
                    "fallbacks": int(sum(r.stats.fallbacks for r in res.records)),
                    "wall_s": wall,
                }
                rows.append(row)
                print(
                    f"{name:13s} n={n:4d} H={h:3d}  "
                    f"median {row['median_step_ms']:8.1f} ms  p95 {row['p95_step_ms']:8.1f}  "
                    f"per vehicle {row['per_vehicle_ms']:6.2f} ms  "
                    f"solver share {100 * row['solver_share']:5.1f} %  "
                    f"iters {row['mean_admm_iterations']:.1f}",
                    flush=True,
                )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
