"""Dashboard responsiveness: key press to visible reaction, 10 vehicles updating at 10 Hz.

Run by hand:  python benchmarks/bench_tui.py [--vehicles 10] [--repeats 30]

The dashboard runs headless (textual's ``run_test``) against the fake station of the
tests (``tests/tui/fakes.py``), which a thread moves on every 100 ms and whose every
operator call blocks ``--call-delay-ms`` (a station applies operator actions at its
next cycle). For each reaction below, the key is posted as a key event (the path a
terminal driver takes) and the clock stops when the reaction is in the rendered
screen (the compositor's strips, i.e. what the next frame paints):

- ``select``: tab moves the selection (the table's ``>`` marker): UI only;
- ``hold ack``: h shows ``> hold vX ...`` in the event log (the command is queued);
- ``hold effect``: h shows the vehicle ``overridden`` in the table (command thread,
  station call, next snapshot poll, table update);
- ``reference``: an arrow key's new reference velocity appears in the status line
  once the station has it;
- ``kill token``: k shows the ``press k again`` prompt (the token came back).

It also times the dashboard's work per 10 Hz poll (``poll + show``: reading the
snapshot and, when it is new, updating every widget). Prints a table and writes
``benchmarks/results/bench_tui.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import textual  # noqa: E402

from groundstation.tui.app import DashboardApp  # noqa: E402
from groundstation.tui.live import LiveSource  # noqa: E402
from tests.tui.fakes import FakeStation  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "bench_tui.json"
WARMUP_ROUNDS = 5


def _screen(app: DashboardApp) -> str:
    return "\n".join(strip.text for strip in app.screen._compositor.render_strips())


async def _until(condition: Callable[[], bool], timeout_s: float = 5.0) -> None:
    deadline = time.perf_counter() + timeout_s
    while not condition():
        if time.perf_counter() > deadline:
            raise TimeoutError("no reaction within the timeout")
        await asyncio.sleep(0.004)  # a screen render costs ~1 ms: leave the app room


async def _react(app: DashboardApp, key: str, visible: Callable[[str], bool]) -> float:
    """Post ``key``; ms until ``visible(screen text)`` holds."""
    start = time.perf_counter()
    app.simulate_key(key)
    await _until(lambda: visible(_screen(app)))
    return 1e3 * (time.perf_counter() - start)


async def _hold(app: DashboardApp, vid: str) -> tuple[float, float]:
    """Press h: ms until the queued command shows, and until the table shows it held."""
    start = time.perf_counter()
    ack = -1.0
    app.simulate_key("h")

    def held() -> bool:
        nonlocal ack
        screen = _screen(app)
        if ack < 0 and f"> hold {vid} ..." in screen:
            ack = 1e3 * (time.perf_counter() - start)
        return "overridden" in _row(screen, vid)

    await _until(held)
    effect = 1e3 * (time.perf_counter() - start)
    return (ack if ack >= 0 else effect), effect


def _row(text: str, vid: str) -> str:
    for line in text.splitlines():
        if line.lstrip(" >").startswith(vid + " "):
            return line
    return ""


async def run(vehicles: int, repeats: int, call_delay_ms: float) -> dict[str, list[float]]:
    fake = FakeStation(vehicles, call_delay_s=1e-3 * call_delay_ms)
    app = DashboardApp(LiveSource(fake, kill_window_s=3.0))
    stop = threading.Event()

    def ticker() -> None:  # the station's 10 Hz cycle
        while not stop.wait(0.1):
            fake.tick(0.1)

    update_ms: list[float] = []
    original = app.refresh_snapshot

    def timed_refresh() -> None:
        start = time.perf_counter()
        original()
        update_ms.append(1e3 * (time.perf_counter() - start))

    app.refresh_snapshot = timed_refresh  # type: ignore[method-assign]
    out: dict[str, list[float]] = {
        k: [] for k in ("select", "hold ack", "hold effect", "reference", "kill token")
    }
    thread = threading.Thread(target=ticker, name="fake-station", daemon=True)
    async with app.run_test(size=(120, 40)) as pilot:
        thread.start()
        for _ in range(4):  # connect, prearm, arm, take off
            fake.proceed()
        fake.settle()
        fake.proceed()  # flock
        await pilot.pause(0.3)
        update_ms.clear()
        for r in range(-WARMUP_ROUNDS, repeats):
            if r == 0:  # textual's first frames of each kind are slow: not measured
                for values in out.values():
                    values.clear()
                update_ms.clear()
            # select: the > marker lands on the next vehicle
            target = fake.vehicles[(app.selected + 1) % vehicles].vid
            out["select"].append(
                await _react(app, "tab", lambda s: _row(s, target)[1:2] == ">")  # noqa: B023
            )
            vid = fake.vehicles[app.selected].vid
            ack, effect = await _hold(app, vid)
            out["hold ack"].append(ack)
            out["hold effect"].append(effect)
            with fake._lock:  # back into the flock for the next round
                fake.vehicle(vid).status, fake.vehicle(vid).mode = "flocking", "GUIDED"
            base = app._reference_target or (float(fake.reference_velocity[0]), 0.0)
            key, vx = ("right", base[0] + 0.1) if r % 2 == 0 else ("left", base[0] - 0.1)
            shown = f"ref ({vx:+.1f},+0.0)"
            out["reference"].append(await _react(app, key, lambda s: shown in s))  # noqa: B023
            out["kill token"].append(await _react(app, "k", lambda s: "press k again" in s))
            app.simulate_key("escape")
            await _until(lambda: app.pending_kill is None and app.commands_in_flight == 0)
        stop.set()
    thread.join()
    out["poll + show"] = update_ms
    return out


def _stats(values: list[float]) -> dict[str, float]:
    ordered = sorted(values)
    p95 = ordered[min(len(ordered) - 1, round(0.95 * (len(ordered) - 1)))]
    return {
        "n": len(values),
        "p50_ms": statistics.median(values),
        "p95_ms": p95,
        "max_ms": max(values),
        "mean_ms": statistics.fmean(values),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--call-delay-ms", type=float, default=50.0)
    args = parser.parse_args()
    results = asyncio.run(run(args.vehicles, args.repeats, args.call_delay_ms))
    rows = {name: _stats(values) for name, values in results.items()}
    print(
        f"dashboard, {args.vehicles} vehicles at 10 Hz, station calls block "
        f"{args.call_delay_ms:g} ms, snapshot poll 100 ms"
    )
    print(f"{'reaction':<14}{'n':>5}{'p50 ms':>10}{'p95 ms':>10}{'max ms':>10}")
    for name, row in rows.items():
        print(
            f"{name:<14}{row['n']:>5}{row['p50_ms']:>10.1f}{row['p95_ms']:>10.1f}"
            f"{row['max_ms']:>10.1f}"
        )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {
                "meta": {
                    "machine": platform.platform(),
                    "cpus": os.cpu_count(),
                    "python": platform.python_version(),
                    "textual": textual.__version__,
                    "vehicles": args.vehicles,
                    "repeats": args.repeats,
                    "warmup_rounds": WARMUP_ROUNDS,
                    "call_delay_ms": args.call_delay_ms,
                    "poll_interval_ms": 100,
                    "terminal": "headless 120x40 (run_test); a real terminal adds its output",
                },
                "rows": rows,
            },
            indent=1,
        )
        + "\n"
    )
    print(f"results: {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
