"""Mocap at 100 Hz for 10 bodies: frame-to-pose-published latency and receiver drops.

Run by hand:  python benchmarks/bench_mocap.py [--bodies 10] [--rate 100] [--seconds 10]

Starts the simulated mocap (``python -m sim.mocap``) in a child process, so that the
receiver shares no interpreter (and no GIL) with the sender, and reads it with a
:class:`bridges.mocap.MocapSource` in this process. Both stamp with ``time.monotonic``
(CLOCK_MONOTONIC, one clock for the whole host), so for every published snapshot

* capture -> received: the frame's capture time (sender) to its reception (receiver);
* received -> published: tracking (gates, transform, Kalman filter) and the snapshot;
* capture -> published: the sum, i.e. how old a pose is when the station can read it.

Frames "dropped by the receiver" are those the sender put on the wire for this
subscriber but the tracker never processed (the kernel dropped them from a full socket
buffer, or they arrived out of order): counted after the sender is paused and the
receiver has drained. Prints a table and writes ``benchmarks/results/bench_mocap.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridges.mocap import MocapConfig, MocapSnapshot, MocapSource  # noqa: E402


class Mocap:
    """The child process running ``python -m sim.mocap``, driven through its stdin."""

    def __init__(self, bodies: int, rate_hz: float) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim.mocap", "--bodies", str(bodies), "--rate", str(rate_hz)],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        first = self.proc.stdout.readline().split()
        if len(first) != 2 or first[0] != "mocap" or self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"sim.mocap did not start: {first}")
        host, port = first[1].removeprefix("udp://").rsplit(":", 1)
        self.address = (host, int(port))

    def command(self, line: str) -> str:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        answer = self.proc.stdout.readline().strip()
        if not answer.startswith("ok"):
            raise RuntimeError(f"{line!r}: {answer}")
        return answer

    def state(self) -> dict[str, Any]:
        return dict(json.loads(self.command("state").removeprefix("ok state ")))

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.command("quit")
                self.proc.wait(timeout=5)
            except (RuntimeError, OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(timeout=5)


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * (len(ordered) - 1) + 0.5))]


def run(bodies: int, rate_hz: float, seconds: float, warmup_s: float) -> dict[str, Any]:
    mocap = Mocap(bodies, rate_hz)
    measured_rate_hz: float | None = None
    samples: list[tuple[float, float, float]] = []  # (capture->receive, receive->publish, total)
    lock = threading.Lock()
    recording = threading.Event()

    def on_publish(snapshot: MocapSnapshot) -> None:  # on the mocap thread
        published = time.monotonic()
        capture, receive = snapshot.frame_capture_time_s, snapshot.frame_receive_time_s
        if not recording.is_set() or capture is None or receive is None:
            return
        with lock:
            samples.append((receive - capture, published - receive, published - capture))

    names = {f"cf{i + 1}": f"v{i + 1}" for i in range(bodies)}
    config = MocapConfig(names, expected_rate_hz=rate_hz, max_latency_s=0.02)
    source = MocapSource.from_sim_stream(mocap.address, config, on_publish=on_publish)
    try:
        source.start()
        if not source.wait_for(lambda s: len(s.poses) == bodies, 5.0):
            raise RuntimeError("not every body tracked after 5 s")
        time.sleep(warmup_s)  # a benchmark runs for a set time; nothing is awaited here
        recording.set()
        cpu0, wall0 = time.process_time(), time.monotonic()
        time.sleep(seconds)
        cpu_s, wall_s = time.process_time() - cpu0, time.monotonic() - wall0
        recording.clear()
        measured_rate_hz = source.snapshot().rate_hz
        logging.getLogger("bridges.mocap").setLevel(logging.ERROR)  # the pause is on purpose
        mocap.command("pause")
        time.sleep(0.2)  # let the last datagrams arrive and be processed
        sent = sum(s["frames_sent"] for s in mocap.state()["subscribers"])
        snap = source.snapshot()
    finally:
        source.close()
        mocap.close()
    counts = snap.counts
    processed = counts.frames_received
    with lock:
        data = list(samples)
    columns = list(zip(*data, strict=True))
    result: dict[str, Any] = {
        "bodies": bodies,
        "rate_hz": rate_hz,
        "seconds": seconds,
        "snapshots_measured": len(data),
        "latency_ms": {
            name: {
                "p50": 1e3 * statistics.median(col),
                "p90": 1e3 * percentile(list(col), 0.90),
                "p99": 1e3 * percentile(list(col), 0.99),
                "max": 1e3 * max(col),
            }
            for name, col in zip(
                ("capture_to_received", "received_to_published", "capture_to_published"),
                columns,
                strict=True,
            )
        },
        "frames": {
            "sent_to_receiver": sent,
            "processed": processed,
            "dropped_by_receiver": sent - processed,
            "gaps_seen": counts.frames_missed,
            "out_of_order": counts.frames_out_of_order,
            "malformed": counts.reader_malformed,
        },
        "bodies_accepted": counts.bodies_accepted,
        "rejected": {"nan": counts.nan_rejected, "jump": counts.jump_rejected},
        "measured_rate_hz": measured_rate_hz,
        "receiver_cpu_percent_of_one_core": 100.0 * cpu_s / wall_s,
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
        },
    }
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bodies", type=int, default=10)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=1.0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/bench_mocap.json")
    args = ap.parse_args()
    result = run(args.bodies, args.rate, args.seconds, args.warmup)
    print(
        f"mocap {args.bodies} bodies at {args.rate:g} Hz for {args.seconds:g} s "
        f"({result['snapshots_measured']} snapshots)"
    )
    print(f"{'latency (ms)':<24}{'p50':>8}{'p90':>8}{'p99':>8}{'max':>8}")
    for name, row in result["latency_ms"].items():
        print(f"{name:<24}" + "".join(f"{row[k]:>8.3f}" for k in ("p50", "p90", "p99", "max")))
    frames = result["frames"]
    print(
        f"frames: sent {frames['sent_to_receiver']}, processed {frames['processed']}, "
        f"dropped by the receiver {frames['dropped_by_receiver']} "
        f"(gaps {frames['gaps_seen']}, out of order {frames['out_of_order']})"
    )
    print(
        f"measured rate {result['measured_rate_hz']} Hz; receiver CPU "
        f"{result['receiver_cpu_percent_of_one_core']:.1f} % of one core"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
