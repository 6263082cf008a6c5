"""What the flight benchmarks (``bench_runtime.py``, ``bench_experiment.py``) share:
the machine they ran on, a flight summary's figures as JSON, and the printed table."""

from __future__ import annotations

import argparse
import json
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from groundstation.runtime.station import FlightSummary


def cpu_model() -> str:
    """The CPU's model name (Linux), or "" where it cannot be read: the same VM size
    can land on different processors, and the figures differ with them."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def machine() -> dict[str, Any]:
    """The facts of this machine that a figure needs next to it."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": cpu_model(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }


def _percentiles(values: tuple[float, float, float]) -> dict[str, float]:
    return dict(zip(("p50", "p99", "max"), values, strict=True))


def add_processes_argument(ap: argparse.ArgumentParser) -> None:
    """``--processes``: the mission's ``controller_processes`` for the flight."""
    ap.add_argument(
        "--processes",
        type=int,
        default=0,
        help="processes running the controllers (mission.controller_processes; 0: one per CPU)",
    )


def flight_figures(s: FlightSummary) -> dict[str, Any]:
    """The timing and safety figures of a flight, for the JSON result."""
    return {
        "completed": s.completed,
        "controller_processes": s.controller_processes,
        "flock_s": s.flock_s,
        "cycles": s.cycles,
        "missed_deadlines": s.missed_deadlines,
        "lateness_ms": _percentiles(s.lateness_ms),
        "dmpc_step_ms": _percentiles(s.compute_ms),
        "pose_to_setpoint_ms": _percentiles(s.latency_ms),
        "min_separation_m": s.min_separation_m,
        "separation_violations": s.separation_violations,
        "interlock_events": [f"{e.kind} {e.vehicle_id}: {e.detail}" for e in s.events],
    }


def timing_rows(s: FlightSummary) -> list[tuple[str, str]]:
    """The table rows every flight benchmark prints."""
    return [
        ("controller processes", f"{s.controller_processes}"),
        ("missed deadlines", f"{s.missed_deadlines}"),
        ("lateness p50 / p99 / max", "{:.1f} / {:.1f} / {:.1f} ms".format(*s.lateness_ms)),
        ("DMPC step p50 / p99 / max", "{:.1f} / {:.1f} / {:.1f} ms".format(*s.compute_ms)),
        ("pose→setpoint p50 / p99", "{:.1f} / {:.1f} ms".format(*s.latency_ms[:2])),
    ]


def report(result: dict[str, Any], rows: Sequence[tuple[str, str]], out: Path) -> None:
    """Write ``result`` to ``out`` as JSON and print ``rows`` as a two-column table."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    print(f"wrote {out}")
