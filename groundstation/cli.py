"""Command line: ``groundstation run | sitl | simulate | montecarlo | plot | scenarios``."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from groundstation import __version__
from groundstation.control.committed import safety_range_m
from groundstation.control.factory import CONTROLLERS, make_controller
from groundstation.control.model import (
    DoubleIntegrator,
    assumption2_holds,
    assumption2_message,
    lemma1_bounds,
)
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.errors import GroundStationError

if TYPE_CHECKING:
    from groundstation.control.gap import CostGap
    from groundstation.control.guarantee import Guarantees
    from groundstation.control.types import StepRecord
    from groundstation.missions import Mission
    from groundstation.runtime.station import FlightSummary
    from sim.runner import RunResult


def _console(stderr: bool = False) -> Console:
    return Console(stderr=stderr, highlight=False, soft_wrap=True)


def _progress(console: Console) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=True,
    )


def paper_warnings(flock: FlockParams, admm: AdmmParams) -> list[str]:
    """What the configuration contradicts in the paper's assumptions (Lemma 1, Assumption 2)."""
    out: list[str] = []
    bounds = lemma1_bounds(DoubleIntegrator(flock.dim, flock.sample_time_s), admm.epsilon)
    if not bounds.feasible_for(flock.max_accel_mps2):
        msg = (
            f"Lemma 1 at ε = {admm.epsilon:g}, T_s = {flock.sample_time_s:g} s gives "
            f"η1 = {bounds.eta1_mps2:.3g} and η2 = {bounds.eta2_mps2:.3g} m/s² against "
            f"ū = {flock.max_accel_mps2:g}: the tightened input set (13) is empty"
        )
        if admm.tightening == "lemma1":
            out.append(msg + '; set admm.tightening = "none" to run the untightened controller')
        else:
            out.append(msg + '; running the untightened controller (admm.tightening = "none")')
    if not assumption2_holds(flock):
        if admm.safety_filter:
            hint = (
                f" (the safety filter exchanges commitments within "
                f"{safety_range_m(flock):.3g} m: executed steps keep r_n anyway)"
            )
        elif admm.avoid_uncoordinated:
            hint = (
                " (admm.avoid_uncoordinated is on: mates within that reach are avoided as"
                " moving obstacles)"
            )
        else:
            hint = (
                "; admm.avoid_uncoordinated = true avoids mates within that reach as"
                " moving obstacles, admm.safety_filter = true keeps r_n by construction"
            )
        out.append(assumption2_message(flock) + hint)
    return out


def _cmd_scenarios(_: argparse.Namespace) -> int:
    from sim.scenario import builtin_scenarios, load_builtin

    table = Table(title="Built-in scenarios")
    for col in ("name", "n", "dim", "steps", "T_s [s]", "H", "obstacles"):
        table.add_column(col)
    for name in builtin_scenarios():
        sc = load_builtin(name)
        table.add_row(
            name,
            str(sc.initial_state.n),
            str(sc.flock.dim),
            str(sc.steps),
            f"{sc.flock.sample_time_s:g}",
            str(sc.flock.horizon),
            str(len(sc.obstacles)),
        )
    _console().print(table)
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    import numpy as np

    from groundstation.control.dmpc import DmpcController
    from groundstation.control.types import FlockState
    from groundstation.log.mcap_log import FlightLogWriter, run_metadata
    from groundstation.runtime.gap import TOPIC_COST_GAP, GapMonitor, cost_gap_payload
    from sim.runner import run_scenario
    from sim.scenario import resolve_scenario, with_overrides

    out = _console()
    err = _console(stderr=True)
    sc = resolve_scenario(args.scenario)
    sc = with_overrides(sc, steps=args.steps, seed=args.seed, epsilon=args.epsilon, rho=args.rho)
    if args.no_safety_filter:
        sc = dataclasses.replace(sc, admm=dataclasses.replace(sc.admm, safety_filter=False))
    if args.controller == "dmpc":
        for w in paper_warnings(sc.flock, sc.admm):
            err.print(f"[bold]warning:[/bold] {w}")
    ctrl = make_controller(args.controller, sc.flock, sc.admm, sc.initial_state.n)
    writer = None
    if args.log is not None:
        args.log.parent.mkdir(parents=True, exist_ok=True)
        meta = run_metadata(
            scenario=sc.name,
            controller=ctrl.name,
            flock=sc.flock,
            n=sc.initial_state.n,
            admm=sc.admm if ctrl.name == "dmpc" else None,
            extra={"seed": str(sc.seed)},
        )
        writer = FlightLogWriter(args.log, metadata=meta)
    dmpc = ctrl if isinstance(ctrl, DmpcController) and args.cost_gap_every > 0 else None
    gaps = GapMonitor(sc.flock, args.cost_gap_every) if dmpc is not None else None
    found: list[CostGap] = []

    def log_gaps(new: list[CostGap]) -> None:
        found.extend(new)
        if writer is None:
            return
        for g in new:
            writer.write_event(TOPIC_COST_GAP, cost_gap_payload(g), g.k * sc.flock.sample_time_s)

    try:
        with _progress(err) as progress:
            task = progress.add_task(f"{sc.name} / {ctrl.name}", total=sc.steps)

            def on_step(record: StepRecord) -> None:
                if writer is not None:
                    writer.write_step(record)
                if gaps is not None and dmpc is not None:
                    state = FlockState(record.position_m, record.velocity_mps)
                    plans = np.stack(
                        [
                            r.plan_mps2 if r.nominal_mps2 is None else r.nominal_mps2
                            for r in dmpc.last_results
                        ]
                    )
                    gaps.offer(record.k, state, record.reference, record.obstacles, plans)
                    log_gaps(gaps.results())
                progress.advance(task)

            result = run_scenario(sc, ctrl, on_step=on_step)
            if gaps is not None:
                log_gaps(gaps.results(wait_s=10.0))
    finally:
        if gaps is not None:
            gaps.close()
        if writer is not None:
            writer.close()
    # The floor a run is held to: with the safety filter the executed steps keep r_n by
    # construction (docs/paper-notes.md, "Separation by committed plans"); the paper's
    # controller alone promises r_n − α (Lemma 1, (14)); the baselines r_n.
    alpha = lemma1_bounds(DoubleIntegrator(sc.flock.dim, sc.flock.sample_time_s), sc.admm.epsilon)
    relaxed = ctrl.name == "dmpc" and not sc.admm.safety_filter
    out.print(
        summary_table(
            result, alpha.alpha_m if relaxed else 0.0, gaps=found if gaps is not None else None
        )
    )
    if args.log is not None:
        out.print(f"log: {args.log}")
    if args.plots is not None:
        from groundstation.log.mcap_log import flight_log_from_records, read_flight_log
        from groundstation.plots import plot_flight_log

        log = (
            read_flight_log(args.log)
            if args.log is not None
            else flight_log_from_records(
                result.records,
                run_metadata(
                    scenario=sc.name, controller=ctrl.name, flock=sc.flock, n=sc.initial_state.n
                ),
            )
        )
        for path in plot_flight_log(log, args.plots):
            out.print(f"plot: {path}")
    return 0


def summary_table(
    result: RunResult, alpha_m: float, *, gaps: Sequence[CostGap] | None = None
) -> Table:
    """The run summary printed by ``simulate`` (with the cost gaps to centralized MPC
    sampled in the background, if any)."""
    from groundstation.control.metrics import summarize

    sc = result.scenario
    f = sc.flock
    met = summarize(result.records, f, alpha_m=alpha_m)
    table = Table(title=f"{sc.name}: {result.controller_name}, {met.steps} steps")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("bound", justify="right")
    rows = [
        ("min separation [m]", f"{met.min_separation_m:.3f}", f">= {f.r_sep_m - alpha_m:.3f}"),
        ("separation violations", str(met.separation_violations), "0"),
        ("min obstacle clearance [m]", f"{met.min_obstacle_clearance_m:.3f}", ">= 0"),
        ("max speed [m/s]", f"{met.max_speed_mps:.3f}", f"<= {f.max_speed_mps:g}"),
        ("max input [m/s²]", f"{met.max_input_mps2:.3f}", f"<= {f.max_accel_mps2:g}"),
        ("tracking error e(k), final", f"{met.final_tracking_error:.3f}", ""),
        ("tracking error, last 20 %", f"{met.tail_tracking_error:.3f}", ""),
        ("deviation energy v(k), mean [m²]", f"{met.mean_deviation_energy:.3f}", ""),
        ("edges |E(k)|, mean", f"{met.mean_edges:.2f}", ""),
        ("ADMM iterations, mean / max", f"{met.mean_iterations:.2f} / {met.max_iterations}", ""),
        ("ADMM iterations per vehicle, mean", f"{met.mean_vehicle_iterations:.2f}", ""),
        ("ADMM residual, max", f"{met.max_residual:.3g}", ""),
        ("fallbacks / infeasible QPs", f"{met.total_fallbacks} / {met.total_infeasible}", ""),
        (
            "compute per step, median / p95 [ms]",
            f"{met.median_compute_ms:.1f} / {met.p95_compute_ms:.1f}",
            "",
        ),
        ("solver per step, median [ms]", f"{met.median_solver_ms:.1f}", ""),
    ]
    bounds = [r.stats.separation_bound_m for r in result.records]
    if any(math.isfinite(b) for b in bounds):
        rows.insert(
            1,
            (
                "separation by construction, min [m]",
                f"{min(bounds):.3f}",
                f">= {f.r_sep_m:.3f}",
            ),
        )
        changed = sum(r.stats.filtered - r.stats.kept for r in result.records)
        kept = sum(r.stats.kept for r in result.records)
        relaxed = sum(r.stats.relaxed for r in result.records)
        steps = len(result.records) * result.scenario.initial_state.n
        rows.append(
            (
                "safety filter: changed / kept / relaxed",
                f"{changed} / {kept} / {relaxed} of {steps}",
                "",
            )
        )
    if gaps is not None:
        from groundstation.runtime.gap import median_gap

        rows.append(
            (
                "cost gap to centralized MPC, median",
                f"{100.0 * median_gap(gaps):+.1f} % ({len(gaps)} samples)",
                "",
            )
        )
    for name, value, bound in rows:
        table.add_row(escape(name), value, escape(bound))
    return table


def _cmd_run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from groundstation.missions import resolve_mission
    from groundstation.runtime.flight import assemble_flight

    out = _console()
    mission = resolve_mission(args.mission)
    for w in paper_warnings(mission.flock, mission.admm):
        _console(stderr=True).print(f"[yellow]warning:[/yellow] {escape(w)}")
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        out.print(f"signal {signal.Signals(signum).name}: landing every vehicle")
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with assemble_flight(
            mission,
            sitl=args.sitl,
            sitl_args=args.sitl_arg or (),
            log_path=args.log,
            announce=lambda line: out.print(escape(line)),
            progress=lambda line: out.print(escape(line)),
            stop=stop,
        ) as flight:
            summary = flight.fly()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    out.print(flight_table(summary))
    if summary.log_path:
        out.print(f"log: {summary.log_path}")
    return flight_exit_code(summary)


EXIT_ENDED_EARLY = 1
EXIT_COMPLETED_WITH_PROBLEMS = 3


def flight_exit_code(summary: FlightSummary) -> int:
    """0: the flight completed as told; 1 (:data:`EXIT_ENDED_EARLY`): it ended early
    (an abort, a stop request); 3 (:data:`EXIT_COMPLETED_WITH_PROBLEMS`): the sequence
    ran but a vehicle did not fly the flock as told (``FlightSummary.problems``).
    2 is a mistake in the mission or the command line, before anything flew."""
    if not summary.completed:
        return EXIT_ENDED_EARLY
    return EXIT_COMPLETED_WITH_PROBLEMS if summary.problems else 0


def flight_outcome(summary: FlightSummary) -> str:
    """``completed``, ``completed with N problems: ...`` or ``ended early (...)``."""
    if not summary.completed:
        return f"ended early ({summary.reason})"
    if summary.problems:
        count = len(summary.problems)
        noun = "problem" if count == 1 else "problems"
        return f"completed with {count} {noun}: " + "; ".join(summary.problems)
    return "completed"


def _spread_ms(name: str, values: tuple[float, float, float], *, peak: bool = False) -> str:
    """``name p50 a / p99 b [/ max c] ms``, or that there were none (never nan)."""
    p50, p99, mx = values
    if not all(math.isfinite(x) for x in values):
        return f"{name}: none"
    tail = f" / max {mx:.1f}" if peak else ""
    return f"{name} p50 {p50:.1f} / p99 {p99:.1f}{tail} ms"


def flight_caption(summary: FlightSummary) -> str:
    """The figures under the flight table; a figure with nothing measured says so (a
    flight that never reached its control cycles shows no nan or inf)."""
    if math.isfinite(summary.min_separation_m):
        separation = (
            f"min separation {summary.min_separation_m:.2f} m "
            f"(floor {summary.separation_floor_m:.2f}), "
            f"{summary.separation_violations} violations"
        )
    else:
        separation = (
            f"min separation: no two vehicles flew together "
            f"(floor {summary.separation_floor_m:.2f})"
        )
    return (
        f"{summary.cycles} cycles, {summary.missed_deadlines} missed deadlines; "
        f"{_spread_ms('lateness', summary.lateness_ms, peak=True)}; "
        f"{_spread_ms('DMPC step', summary.compute_ms)}; "
        f"{_spread_ms('pose→setpoint', summary.latency_ms)}; "
        f"{separation}; {len(summary.events)} interlock events"
    )


def flight_table(summary: FlightSummary) -> Table:
    """The final summary of a flight as a table."""
    table = Table(title=escape(f"flight {summary.mission}: {flight_outcome(summary)}"))
    table.add_column("vehicle")
    columns = ("status", "took off", "landed", "armed", "interlock", "setpoints", "max gap [ms]")
    for col in (*columns, "late steps"):
        table.add_column(escape(col), justify="right")
    for v in summary.vehicles:
        table.add_row(
            v.vehicle_id,
            v.status,
            "yes" if v.took_off else "no",
            "yes" if v.landed else "no",
            "yes" if v.armed else "no",
            v.action,
            str(v.setpoints_sent),
            f"{1e3 * v.max_setpoint_gap_s:.0f}",
            str(v.late_plan_steps),
        )
    table.caption = flight_caption(summary)
    return table


def _cmd_check(args: argparse.Namespace) -> int:
    """Validate a mission without flying it: what it flies, and what holds for its numbers."""
    from groundstation.control.guarantee import guarantees
    from groundstation.missions import resolve_mission

    mission = resolve_mission(args.mission)  # a ConfigError names the file and the key
    out = _console()
    warnings = paper_warnings(mission.flock, mission.admm)
    for w in warnings:
        _console(stderr=True).print(f"[yellow]warning:[/yellow] {escape(w)}")
    out.print(check_table(mission, guarantees(mission.flock, mission.admm)))
    out.print(
        escape(
            f"mission {mission.settings.name}: valid"
            + (f" ({len(warnings)} warning{'s' if len(warnings) > 1 else ''})" if warnings else "")
            + "; nothing was connected or flown"
        )
    )
    return 0


def check_table(mission: Mission, g: Guarantees) -> Table:
    """What ``groundstation check`` reports of a valid mission."""
    f, fence = mission.flock, mission.fence
    table = Table(title=escape(f"mission {mission.settings.name} ({mission.source})"))
    table.add_column("")
    table.add_column("")

    def yes(ok: bool) -> str:
        return "holds" if ok else "[bold red]does not hold[/bold red]"

    kinds = sorted(
        {
            f"{v.bridge}/{v.autopilot}" if v.bridge == "mavlink" else v.bridge
            for v in mission.vehicles
        }
    )
    table.add_row("vehicles", escape(f"{len(mission.vehicles)} ({', '.join(kinds)})"))
    for v in mission.vehicles:
        x, y = (float(c) for c in v.start_enu_m)
        table.add_row(escape(f"  {v.vehicle_id}"), escape(f"{v.address}, start ({x:g}, {y:g}) m"))
    steps = []
    for step in mission.sequence:
        if step.action == "takeoff" and step.altitude_m is not None:
            steps.append(f"takeoff {step.altitude_m:g} m")
        elif step.action == "flock" and step.duration_s is not None:
            steps.append(f"flock {step.duration_s:g} s")
        else:
            steps.append(step.action)
    table.add_row("sequence", escape(" → ".join(steps)))
    table.add_row(
        "flock",
        escape(
            f"H {f.horizon}, T_s {f.sample_time_s:g} s, v̄ {f.max_speed_mps:g} m/s, "
            f"ū {f.max_accel_mps2:g} m/s², r_n {f.r_sep_m:g} m, r_c {f.r_comm_m:g} m"
        ),
    )
    table.add_row("separation floor r_n − α", f"{f.r_sep_m - g.alpha_m:.3f} m")
    table.add_row(
        "Lemma 1 (13)",
        yes(g.lemma1_holds)
        + escape(
            f": η1 + η2 = {g.eta1_mps2 + g.eta2_mps2:.3f} against ū {f.max_accel_mps2:g} m/s²"
        ),
    )
    table.add_row(
        "Assumption 2",
        yes(g.assumption2_holds)
        + escape(
            f": r_c {g.r_comm_m:g} m against 2(H+1)T_s v̄ + r_n = {g.assumption2_range_m:.2f} m"
        ),
    )
    table.add_row(
        "safety filter",
        escape(f"on: keeps r_n between executed steps (range {g.safety_range_m:.2f} m)")
        if g.safety_filter
        else "off (the paper's controller alone: floor r_n − α)",
    )
    if fence is None:
        table.add_row("geofence", "none")
    else:
        lo, hi = fence.polygon_enu_m.min(axis=0), fence.polygon_enu_m.max(axis=0)
        table.add_row(
            "geofence",
            escape(
                f"{len(fence.polygon_enu_m)} corners within x {lo[0]:g}..{hi[0]:g} m, "
                f"y {lo[1]:g}..{hi[1]:g} m; "
                f"altitude {fence.altitude_min_m:g}..{fence.altitude_max_m:g} m"
            ),
        )
    for autopilot in ("ardupilot", "px4"):
        rules = mission.parameters.for_autopilot(autopilot)
        if rules and any(
            v.autopilot == autopilot for v in mission.vehicles if v.bridge == "mavlink"
        ):
            table.add_row(
                escape(f"parameters ({autopilot})"),
                escape(", ".join(f"{r.name} {r.describe()}" for r in rules)),
            )
    return table


def _cmd_sitl(args: argparse.Namespace) -> int:
    from sim.sitl import run

    return int(run(args))


def _cmd_montecarlo(args: argparse.Namespace) -> int:
    from groundstation.plots import plot_monte_carlo
    from sim.montecarlo import RunSummary, monte_carlo, paper_cases, write_summary
    from sim.scenario import resolve_scenario, with_overrides

    out = _console()
    err = _console(stderr=True)
    sc = with_overrides(resolve_scenario(args.scenario), rho=args.rho)
    steps = args.steps or sc.steps
    cases = [c for c in paper_cases(tuple(args.epsilons)) if c.controller in args.controllers]
    if not cases:
        raise GroundStationError("no controller selected")
    total = len(cases) * args.runs
    with _progress(err) as progress:
        task = progress.add_task("runs", total=total)

        def tick(s: RunSummary) -> None:
            progress.update(task, advance=1, description=f"{s.label} seed {s.seed}")

        summaries, curves, t_s = monte_carlo(
            sc, cases, args.runs, steps, jobs=args.jobs, first_seed=args.first_seed, progress=tick
        )
    args.out.mkdir(parents=True, exist_ok=True)
    write_summary(summaries, curves, t_s, args.out / "montecarlo.json", scenario=sc)
    write_summary(summaries, curves, t_s, args.out / "montecarlo.csv")
    study = f"{args.runs} runs of {sc.name}, ρ = {sc.admm.rho:g}"
    floors = {s.label: s.floor_m for s in summaries}
    paths = plot_monte_carlo(
        curves,
        t_s,
        args.out,
        subtitle=f"{study}, cap of {sc.admm.max_iterations} ADMM iterations",
        floors=floors,
    )
    table = Table(title=f"Monte Carlo: {study}, {steps} steps each")
    for col in (
        "case",
        "e(k) last 20 %",
        "v(k) mean",
        "|E| mean",
        "min sep [m]",
        "steps < floor",
        "runs < floor",
        "kept / vehicle-steps",
        "fallbacks",
    ):
        table.add_column(escape(col), justify="right")
    n_vehicles = sc.initial_state.n
    by_case: dict[str, list[RunSummary]] = {}
    for s in summaries:
        by_case.setdefault(s.label, []).append(s)
    for case in cases:
        rows = by_case.get(case.label, [])
        if not rows:
            continue
        table.add_row(
            case.label,
            f"{sum(r.tail_tracking_error for r in rows) / len(rows):.3f}",
            f"{sum(r.mean_deviation_energy for r in rows) / len(rows):.3f}",
            f"{sum(r.mean_edges for r in rows) / len(rows):.2f}",
            f"{min(r.min_separation_m for r in rows):.3f}",
            str(sum(r.separation_violations for r in rows)),
            str(sum(r.separation_violations > 0 for r in rows)),
            f"{sum(r.safety_kept for r in rows)} / {sum(r.steps for r in rows) * n_vehicles}",
            str(sum(r.total_fallbacks for r in rows)),
        )
    out.print(table)
    out.print(f"summary: {args.out / 'montecarlo.json'}, {args.out / 'montecarlo.csv'}")
    for p in paths:
        out.print(f"plot: {p}")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from groundstation.log.mcap_log import read_flight_log
    from groundstation.plots import plot_experiment, plot_flight_log

    log = read_flight_log(args.log)
    out_dir = args.out or args.log.with_suffix("")
    paths = plot_flight_log(log, out_dir)
    if args.experiment:
        paths += plot_experiment(log, out_dir)
    for p in paths:
        _console().print(f"plot: {p}")
    return 0


def _cmd_tui(args: argparse.Namespace) -> int:
    from groundstation.tui.launch import run_live, run_replay

    if args.replay is not None:
        run_replay(args.replay, mission=args.mission, paused=args.paused)
        return 0
    summary = run_live(
        args.mission or "sitl-10", sitl=args.sitl, sitl_args=args.sitl_arg or (), log_path=args.log
    )
    if summary is None:
        return 1
    _console().print(flight_table(summary))
    return flight_exit_code(summary)


def _cmd_export(args: argparse.Namespace) -> int:
    from groundstation.export import export_csv

    table = Table(title=f"CSV export of {args.log}")
    for col in ("channel", "file", "rows", "columns"):
        table.add_column(col)
    for item in export_csv(args.log, args.csv, include_scene=args.scene):
        table.add_row(item.topic, str(item.path), str(item.rows), str(len(item.columns)))
    _console().print(table)
    return 0


def _add_sitl_arguments(p: argparse.ArgumentParser) -> None:
    """``--sitl [sim|ardupilot|px4]`` and ``--sitl-arg`` of ``run`` and ``tui``."""
    from groundstation.runtime.autopilot_sitl import SITL_KINDS

    p.add_argument(
        "--sitl",
        nargs="?",
        const="sim",
        default=None,
        choices=SITL_KINDS,
        help="start what stands in for the mission's vehicles: the project's simulated "
        "vehicles (plain --sitl), or real ArduCopter / PX4 SITL instances (--sitl ardupilot, "
        "--sitl px4: ARDUPILOT_SITL / PX4_SITL, else ../shared/ beside the project)",
    )
    p.add_argument(
        "--sitl-arg",
        action="append",
        default=None,
        help="pass an option to what --sitl starts (e.g. --sitl-arg=--fast-boot)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``groundstation`` command."""
    parser = argparse.ArgumentParser(
        prog="groundstation", description="Flocking ground station (DMPC with consensus ADMM)."
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "run",
        help="fly a mission (headless, with progress lines)",
        epilog="exit status: 0 completed; 1 ended early (abort, stop request); 2 a mistake "
        "in the mission or the command line; 3 completed with problems (a vehicle did "
        "not fly the flock as told: left GUIDED/OFFBOARD, never flew it)",
    )
    p.add_argument(
        "mission",
        nargs="?",
        default="sitl-10",
        help="mission TOML file or built-in mission name (default: sitl-10)",
    )
    _add_sitl_arguments(p)
    p.add_argument("--log", type=Path, default=None, help="write the flight as an MCAP file")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser(
        "check",
        help="validate a mission without flying it: what it flies, what holds for its numbers",
        epilog="exit status: 0 valid; 2 a mistake in the mission (the error names the file "
        "and the key)",
    )
    p.add_argument("mission", help="mission TOML file or built-in mission name")
    p.set_defaults(func=_cmd_check)

    from sim.sitl_cli import DESCRIPTION as sitl_description
    from sim.sitl_cli import add_arguments as add_sitl_simulator_arguments

    p = sub.add_parser(
        "sitl",
        help="simulated MAVLink vehicles: sitl --vehicles N [--base-port P]",
        description=sitl_description,
    )
    add_sitl_simulator_arguments(p)
    p.set_defaults(func=_cmd_sitl)

    p = sub.add_parser("simulate", help="run a scenario in the double-integrator simulator")
    p.add_argument("scenario", help="built-in scenario name (see 'scenarios') or a TOML file")
    p.add_argument("--controller", choices=CONTROLLERS, default="dmpc")
    p.add_argument("--steps", type=int, default=None, help="override the scenario's steps")
    p.add_argument("--seed", type=int, default=None, help="override the random placement seed")
    p.add_argument("--epsilon", type=float, default=None, help="override the ADMM ε of (12)")
    p.add_argument("--rho", type=float, default=None, help="override the ADMM penalty ρ of (10)")
    p.add_argument(
        "--no-safety-filter",
        action="store_true",
        help="the paper's controller alone (admm.safety_filter = false): held to r_n − α, not r_n",
    )
    p.add_argument("--log", type=Path, default=None, help="write the run as an MCAP file")
    p.add_argument("--plots", type=Path, default=None, help="write Figs. 1-5 into this folder")
    p.add_argument(
        "--cost-gap-every",
        type=int,
        default=10,
        metavar="N",
        help="DMPC: every N steps, solve centralized MPC for the same step in a background "
        "process and report the cost gap (0: off; default 10)",
    )
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("montecarlo", help="compare controllers over random runs (Figs. 6-8)")
    p.add_argument("--scenario", default="paper")
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--epsilons", type=float, nargs="+", default=[0.1, 0.5, 1.0])
    p.add_argument("--rho", type=float, default=None, help="override the ADMM penalty ρ of (10)")
    p.add_argument("--controllers", nargs="+", choices=CONTROLLERS, default=list(CONTROLLERS))
    p.add_argument("--jobs", type=int, default=1, help="worker processes")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/montecarlo"))
    p.set_defaults(func=_cmd_montecarlo)

    p = sub.add_parser("plot", help="the paper's figures from a flight log")
    p.add_argument("log", type=Path)
    p.add_argument("--out", type=Path, default=None, help="folder (default: next to the log)")
    p.add_argument("--experiment", action="store_true", help="also Figs. 11-14")
    p.set_defaults(func=_cmd_plot)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.set_defaults(func=_cmd_scenarios)

    p = sub.add_parser("tui", help="fly a mission with the terminal dashboard, or replay a log")
    p.add_argument(
        "mission",
        nargs="?",
        default=None,
        help="mission file or built-in name (default sitl-10); with --replay: its fence",
    )
    p.add_argument("--replay", type=Path, default=None, help="replay this MCAP log instead")
    p.add_argument("--paused", action="store_true", help="replay: start paused")
    _add_sitl_arguments(p)
    p.add_argument("--log", type=Path, default=None, help="write the flight as an MCAP file")
    p.set_defaults(func=_cmd_tui)

    p = sub.add_parser("export", help="write a log's channels as CSV files")
    p.add_argument("log", type=Path, help="the MCAP flight log")
    p.add_argument("--csv", type=Path, required=True, help="folder for the CSV files")
    p.add_argument("--scene", action="store_true", help="also /foxglove/scene (large)")
    p.set_defaults(func=_cmd_export)

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    parser = build_parser()
    given = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(given)
    try:
        return int(args.func(args))
    except GroundStationError as e:
        _console(stderr=True).print(f"[bold red]error:[/bold red] {e}")
        return 2
    except KeyboardInterrupt:
        _console(stderr=True).print("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
