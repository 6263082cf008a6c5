"""How real ArduCopter and PX4 answer the station's setpoints: velocity response, lag, overshoot.

Run by hand:  python benchmarks/bench_autopilot_dynamics.py [--autopilot ardupilot px4]
              python benchmarks/bench_autopilot_dynamics.py --autopilot sim-ardupilot sim-px4

Starts one real SITL vehicle (``groundstation.runtime.autopilot_sitl``; ArduCopter with a
fast boot, then at speed 1) in a private network namespace, takes off to 3 m in GUIDED /
OFFBOARD and flies, along north, the setpoint kinds the station can send
(SET_POSITION_TARGET_LOCAL_NED, 10 Hz, each re-sent at 20 Hz like the bridge does):

* ``step``: velocity-only steps (type_mask 3527) 0 → 0.5 → 1.0 → 0 m/s;
* ``ramp_ff``: a ramp 0 → 1 m/s at 1 m/s² and back, velocity + acceleration
  feed-forward (3079);
* ``station_ff`` / ``station_vel``: the station's own law while it accelerates a
  vehicle at ū toward v̄: v = v_meas + T_s u, u = ū until v_meas reaches v̄ (then what
  brings it to v̄), the velocity clamped to v̄ as the choke point does, with the
  acceleration sent as feed-forward (3079, what the station sends) or not (3527);
* ``accel``: acceleration only (3135) ±1 m/s² pulses;
* ``loss_ff`` / ``loss_vel``: the station's law, then the setpoints stop mid-acceleration
  (a cut link): what the vehicle does on its own (ArduCopter: GUID_TIMEOUT).

It records LOCAL_POSITION_NED at 50 Hz, fits to each velocity-only step a first-order
response with dead time (K, τ, θ) and a second-order one (ω, ζ, θ), and reports overshoot,
10-90 % rise time, the top speed of each run, and the dead time. Prints a table, writes
``benchmarks/results/bench_autopilot_dynamics.json`` and the figure
``docs/figures/autopilot-velocity-response.png``. ``sim-ardupilot`` / ``sim-px4`` fly the
same experiment against the project's simulated vehicle (``python -m sim.sitl``), to
compare its fitted response with the real stack's. ``--param GUID_OPTIONS=16`` (and the
like) runs the real autopilot with other parameters, ArduCopter's or PX4's (``--out``/``--figure``
name the files).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"

import numpy as np
from _flight import machine
from scipy.optimize import least_squares

from groundstation.missions import Mission, mission_from_mapping
from groundstation.runtime.autopilot_sitl import AutopilotFleet, PrivateNetwork
from groundstation.safety.preflight import parse_parameter_items

ROOT = Path(__file__).resolve().parents[1]
T_S = 0.1  # the station's control period
RESEND_S = 0.05  # the bridge re-sends the latest setpoint at 20 Hz
V_MAX = 1.0  # v̄ of the examples
U_MAX = 1.0  # ū of the examples
ALTITUDE_M = 3.0
MASK = {"vel": 3527, "vel_accel": 3079, "accel": 3135}


def _mission(autopilot: str) -> Mission:
    address = "tcp:127.0.0.1:5760" if autopilot == "ardupilot" else "udpin:0.0.0.0:14540"
    return mission_from_mapping(
        {
            "mission": {"name": "dynamics"},
            "reference": {"position_m": [0.0, 0.0], "velocity_mps": [0.0, 0.0]},
            "vehicles": [
                {
                    "id": "v1",
                    "address": address,
                    "sysid": 1,
                    "start_m": [0.0, 0.0],
                    "autopilot": autopilot,
                }
            ],
        },
        "<bench_autopilot_dynamics>",
    )


# --------------------------------------------------------------------------- the link


@dataclass
class Sample:
    wall_s: float
    boot_s: float
    position_ned_m: tuple[float, float, float]
    velocity_ned_mps: tuple[float, float, float]


@dataclass
class Sent:
    wall_s: float
    mask: int
    velocity_ned_mps: tuple[float, float, float]
    accel_ned_mps2: tuple[float, float, float]


@dataclass
class Run:
    name: str
    samples: list[Sample] = field(default_factory=list)
    sent: list[Sent] = field(default_factory=list)
    stop_wall_s: float = math.nan  # loss runs: when the setpoints stopped


class Vehicle:
    """One autopilot over pymavlink, as simply as the experiment needs (one thread)."""

    def __init__(self, autopilot: str, address: str) -> None:
        from pymavlink import mavutil

        self.autopilot = autopilot
        self.conn = mavutil.mavlink_connection(address, source_system=255, source_component=190)
        self.samples: list[Sample] = []
        self.last: Sample | None = None
        self.mode = -1
        self.armed = False
        self._next_heartbeat = 0.0
        self._recording = False

    def pump(self, seconds: float = 0.0) -> None:
        """Take in everything pending (for ``seconds``), send the 1 Hz GCS heartbeat."""
        end = time.monotonic() + seconds
        while True:
            now = time.monotonic()
            if now >= self._next_heartbeat:
                self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
                self._next_heartbeat = now + 1.0
            msg = self.conn.recv_match(blocking=False)
            if msg is None:
                if time.monotonic() >= end:
                    return
                time.sleep(0.001)
                continue
            if msg.get_srcSystem() != 1:
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.type != 6:
                self.mode = msg.custom_mode
                self.armed = bool(msg.base_mode & 128)
            elif kind == "LOCAL_POSITION_NED":
                s = Sample(
                    time.time(),
                    msg.time_boot_ms / 1e3,
                    (msg.x, msg.y, msg.z),
                    (msg.vx, msg.vy, msg.vz),
                )
                self.last = s
                if self._recording:
                    self.samples.append(s)

    def command(self, cmd: int, *params: float, timeout_s: float = 5.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.command_long_send(1, 1, cmd, 0, *p)
            until = time.monotonic() + 1.0
            while time.monotonic() < until:
                msg = self.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
                self.pump()
                if msg is not None and msg.command == cmd:
                    return int(msg.result)
        raise RuntimeError(f"no COMMAND_ACK for {cmd}")

    def setpoint(self, mask: int, vel: Sequence[float], acc: Sequence[float]) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, 1, mask, 0.0, 0.0, 0.0, *vel, *acc, 0.0, 0.0
        )

    def record(self, on: bool) -> None:
        self._recording = on


def _hold_z(v: Vehicle) -> float:
    """Vertical velocity (NED) that holds the experiment altitude."""
    assert v.last is not None
    return 1.0 * (-ALTITUDE_M - v.last.position_ned_m[2])


def take_off(v: Vehicle) -> None:
    deadline = time.monotonic() + 60.0
    v.conn.mav.command_long_send(1, 1, 511, 0, 32, 20000, 0, 0, 0, 0, 0)  # LOCAL_POSITION_NED 50 Hz
    while v.last is None and time.monotonic() < deadline:
        v.pump(0.1)
    assert v.last is not None, "no LOCAL_POSITION_NED"
    if v.autopilot == "ardupilot":
        v.command(176, 1, 4)  # GUIDED
        v.command(400, 1)
        v.command(22, 0, 0, 0, 0, 0, 0, ALTITUDE_M)
        while v.last.position_ned_m[2] > -(ALTITUDE_M - 0.1) and time.monotonic() < deadline:
            v.pump(0.1)
    else:
        for _ in range(30):  # OFFBOARD needs a stream first
            v.setpoint(MASK["vel"], (0, 0, 0), (0, 0, 0))
            v.pump(0.05)
        v.command(176, 1, 6)  # OFFBOARD
        v.command(400, 1)
        while v.last.position_ned_m[2] > -(ALTITUDE_M - 0.1) and time.monotonic() < deadline:
            v.setpoint(MASK["vel"], (0, 0, max(_hold_z(v), -1.0)), (0, 0, 0))
            v.pump(0.05)
    settle = time.monotonic() + 3.0
    while time.monotonic() < settle:
        v.setpoint(MASK["vel"], (0, 0, _hold_z(v)), (0, 0, 0))
        v.pump(RESEND_S)


Law = Callable[[float, Vehicle], tuple[int, float, float] | None]
"""At time t (s from the run's start): (type mask, north velocity, north acceleration),
or None to stop sending."""


def fly(v: Vehicle, name: str, duration_s: float, law: Law) -> Run:
    """Fly one law at 10 Hz (each setpoint re-sent at 20 Hz), recording everything."""
    run = Run(name)
    v.samples = []
    v.record(True)
    start = time.monotonic()
    next_step = start
    current: tuple[int, float, float] | None = (MASK["vel"], 0.0, 0.0)
    while (now := time.monotonic()) - start < duration_s:
        if now >= next_step:
            current = law(now - start, v)
            next_step += T_S
            if current is None and math.isnan(run.stop_wall_s):
                run.stop_wall_s = time.time()
        if current is not None:
            assert v.last is not None
            mask, vn, an = current
            vz = _hold_z(v) if mask != MASK["accel"] else 0.0
            az = (
                2.0 * _hold_z(v) - 1.5 * v.last.velocity_ned_mps[2]
                if mask == MASK["accel"]
                else 0.0
            )
            vel, acc = (vn, 0.0, vz), (an, 0.0, az)
            v.setpoint(mask, vel, acc)
            run.sent.append(Sent(time.time(), mask, vel, acc))
        v.pump(min(RESEND_S, max(next_step - time.monotonic(), 0.0)))
    v.record(False)
    run.samples = list(v.samples)
    return run


def recover(v: Vehicle) -> None:
    """Back to GUIDED/OFFBOARD, stopped, at the experiment altitude."""
    mode = 4 if v.autopilot == "ardupilot" else 6
    for _ in range(60):
        v.setpoint(MASK["vel"], (0, 0, _hold_z(v)), (0, 0, 0))
        v.pump(RESEND_S)
    if (v.autopilot == "ardupilot" and v.mode != mode) or (
        v.autopilot == "px4" and ((v.mode >> 16) & 0xFF) != mode
    ):
        v.command(176, 1, mode)
    for _ in range(40):
        v.setpoint(MASK["vel"], (0, 0, _hold_z(v)), (0, 0, 0))
        v.pump(RESEND_S)


# --------------------------------------------------------------------------- laws


def steps(t: float, v: Vehicle) -> tuple[int, float, float]:
    vn = 0.0 if t < 1.0 else 0.5 if t < 6.0 else 1.0 if t < 11.0 else 0.0
    return MASK["vel"], vn, 0.0


def ramp_ff(t: float, v: Vehicle) -> tuple[int, float, float]:
    """0 → 1 m/s at 1 m/s², 4 s at 1 m/s, back to 0 at 1 m/s²."""
    if t < 1.0:
        return MASK["vel_accel"], 0.0, 0.0
    if t < 2.0:
        return MASK["vel_accel"], min(U_MAX * (t - 1.0 + T_S), V_MAX), U_MAX
    if t < 6.0:
        return MASK["vel_accel"], V_MAX, 0.0
    if t < 7.0:
        return MASK["vel_accel"], max(V_MAX - U_MAX * (t - 6.0 + T_S), 0.0), -U_MAX
    return MASK["vel_accel"], 0.0, 0.0


def station_law(mask: int, stop_at_s: float = math.inf, lead_s: float = T_S) -> Law:
    """The station's setpoint while it drives a vehicle at ū to v̄ for 5 s, then to rest:
    v = v_meas + lead u (the station's lead is T_s), clamped to v̄ (the choke point),
    u the input toward the target."""

    def law(t: float, v: Vehicle) -> tuple[int, float, float] | None:
        if t >= stop_at_s:
            return None
        assert v.last is not None
        v_meas = v.last.velocity_ned_mps[0]
        target = V_MAX if 1.0 <= t < 6.0 else 0.0
        u = float(np.clip((target - v_meas) / T_S, -U_MAX, U_MAX))
        vn = float(np.clip(v_meas + lead_s * u, -V_MAX, V_MAX))
        return mask, vn, (u if mask == MASK["vel_accel"] else 0.0)

    return law


def accel_pulses(t: float, v: Vehicle) -> tuple[int, float, float]:
    an = U_MAX if 1.0 <= t < 2.0 else -U_MAX if 4.0 <= t < 5.0 else 0.0
    assert v.last is not None
    if t >= 5.0:  # bring it to rest with the same kind of setpoint
        an = float(np.clip(-2.0 * v.last.velocity_ned_mps[0], -U_MAX, U_MAX))
    return MASK["accel"], 0.0, an


# --------------------------------------------------------------------------- analysis


def _aligned(run: Run) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, v_north) of the samples and (t, commanded v_north) of the sends, on one clock:
    the autopilot's boot time mapped onto the wall clock by the smallest arrival delay."""
    boot = np.array([s.boot_s for s in run.samples])
    wall = np.array([s.wall_s for s in run.samples])
    offset = float(np.min(wall - boot))  # the fastest sample's transit as zero
    t0 = run.sent[0].wall_s
    t = boot + offset - t0
    vn = np.array([s.velocity_ned_mps[0] for s in run.samples])
    ts = np.array([s.wall_s - t0 for s in run.sent])
    cmd = np.array([s.velocity_ned_mps[0] for s in run.sent])
    return t, vn, ts, cmd


def _simulate(
    params: Sequence[float], order: int, ts: np.ndarray, cmd: np.ndarray, t: np.ndarray
) -> np.ndarray:
    dt = 0.005
    grid = np.arange(0.0, t[-1] + dt, dt)
    theta = params[-1]
    idx = np.searchsorted(ts, grid - theta, side="right") - 1
    u = np.where(idx >= 0, cmd[np.clip(idx, 0, None)], 0.0)
    x = np.zeros(2)
    out = np.empty_like(grid)
    for k in range(grid.size):
        out[k] = x[0]
        if order == 1:
            gain, tau = params[0], params[1]
            x[0] += dt * (gain * u[k] - x[0]) / tau
        else:
            omega, zeta = params[0], params[1]
            acc = omega**2 * (u[k] - x[0]) - 2.0 * zeta * omega * x[1]
            x[1] += dt * acc
            x[0] += dt * x[1]
    return np.interp(t, grid, out)


DEAD_TIMES_S = np.arange(0.0, 0.405, 0.005)


def _fit(
    order: int, ts: np.ndarray, cmd: np.ndarray, t: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, float]:
    """Least-squares fit of one model; the dead time by a grid search (the residual is
    piecewise constant in it between send instants, so no gradient finds it)."""
    start, low, high = (
        ([1.0, 0.4], [0.5, 0.01], [1.5, 3.0])
        if order == 1
        else ([4.0, 0.8], [0.3, 0.05], [30.0, 3.0])
    )
    best: tuple[float, np.ndarray] = (math.inf, np.zeros(3))
    for theta in DEAD_TIMES_S:

        def residual(p: np.ndarray, theta: float = float(theta)) -> np.ndarray:
            return _simulate([*p, theta], order, ts, cmd, t) - v

        r = least_squares(residual, start, bounds=(low, high))
        cost = float(np.sqrt(np.mean(r.fun**2)))
        if cost < best[0]:
            best = (cost, np.array([*r.x, theta]))
    return best[1], best[0]


def fit_step(run: Run) -> dict[str, Any]:
    """First- and second-order fits with dead time to a velocity-only run."""
    t, vn, ts, cmd = _aligned(run)
    keep = t >= 0.0
    t, vn = t[keep], vn[keep]
    fo, fo_rms = _fit(1, ts, cmd, t, vn)
    so, so_rms = _fit(2, ts, cmd, t, vn)
    out: dict[str, Any] = {
        "first_order": {"gain": fo[0], "tau_s": fo[1], "dead_time_s": fo[2], "rms_mps": fo_rms},
        "second_order": {
            "omega_rad_s": so[0],
            "zeta": so[1],
            "dead_time_s": so[2],
            "rms_mps": so_rms,
        },
        "steps": [],
    }
    # each step: overshoot and 10-90 % rise time
    edges = [i for i in range(1, len(cmd)) if abs(cmd[i] - cmd[i - 1]) > 0.2]
    for n, i in enumerate(edges):
        start, before, after = ts[i], cmd[i - 1], cmd[i]
        end = ts[edges[n + 1]] if n + 1 < len(edges) else t[-1]
        window = (t >= start) & (t < end)
        seg_t, seg_v = t[window] - start, vn[window]
        size = after - before
        rel = (seg_v - before) / size
        peak = float(rel.max())
        rise = [
            float(seg_t[np.argmax(rel >= f)]) if (rel >= f).any() else math.nan for f in (0.1, 0.9)
        ]
        out["steps"].append(
            {
                "from_mps": before,
                "to_mps": after,
                "overshoot": peak - 1.0,
                "peak_mps": float(before + peak * size),
                "rise_10_90_s": rise[1] - rise[0],
                "delay_10_s": rise[0],
            }
        )
    return out


def summarize(run: Run) -> dict[str, Any]:
    cmd = _aligned(run)[3]
    speeds = np.hypot(*np.array([s.velocity_ned_mps[:2] for s in run.samples]).T)
    out: dict[str, Any] = {
        "top_speed_mps": float(speeds.max()),
        "top_command_mps": float(np.abs(cmd).max()),
        "samples": len(run.samples),
    }
    if not math.isnan(run.stop_wall_s):
        after = [s for s in run.samples if s.wall_s >= run.stop_wall_s]
        sp = np.hypot(*np.array([s.velocity_ned_mps[:2] for s in after]).T)
        at_stop = float(sp[0])
        moving = [s.wall_s for s, x in zip(after, sp, strict=True) if x > 0.05]
        p0 = np.array(after[0].position_ned_m[:2])
        out.update(
            {
                "speed_at_loss_mps": at_stop,
                "top_speed_after_loss_mps": float(sp.max()),
                "moving_after_loss_s": (moving[-1] - run.stop_wall_s) if moving else 0.0,
                "distance_after_loss_m": float(
                    max(np.linalg.norm(np.array(s.position_ned_m[:2]) - p0) for s in after)
                ),
            }
        )
    return out


# --------------------------------------------------------------------------- main


SIM_PORT = 14_600


@contextlib.contextmanager
def _simulated(personality: str, parameters: dict[str, float]) -> Iterator[str]:
    """The project's simulated vehicle (``python -m sim.sitl``), ready at once: its
    address."""
    argv = [sys.executable, "-m", "sim.sitl", "--vehicles", "1", "--base-port", str(SIM_PORT)]
    argv += ["--autopilot", personality, "--ready-after", "0"]
    for name, value in parameters.items():
        argv += ["--param", f"{name}={value:g}"]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        yield f"udpout:127.0.0.1:{SIM_PORT}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def experiment(
    autopilot: str, workdir: Path, parameters: dict[str, float] | None = None
) -> dict[str, Any]:
    """``autopilot``: ``ardupilot`` / ``px4`` (the real SITL) or ``sim-ardupilot`` /
    ``sim-px4`` (the project's simulated vehicle with that personality)."""
    personality = autopilot.removeprefix("sim-")
    mission = _mission(personality)
    # the parameters are the named stack's own (ArduCopter's or PX4's); the simulated
    # vehicles model ArduCopter's only
    params = parameters if not autopilot.startswith("sim-") or personality == "ardupilot" else None
    vehicle: contextlib.AbstractContextManager[Any]
    if autopilot.startswith("sim-"):
        vehicle = _simulated(personality, params or {})
    else:
        vehicle = AutopilotFleet(
            mission,
            personality,  # type: ignore[arg-type]
            workdir=workdir,
            fast_boot=True,
            wait_ready=True,
            parameters=params,
        )
    with vehicle as fleet:
        address = fleet if isinstance(fleet, str) else mission.vehicles[0].address
        v = Vehicle(personality, address)
        take_off(v)
        runs = [fly(v, "step", 16.0, steps)]
        with ThreadPoolExecutor(1) as pool:  # fit while the vehicle keeps its setpoints
            fitting = pool.submit(fit_step, runs[0])
            while not fitting.done():
                v.setpoint(MASK["vel"], (0, 0, _hold_z(v)), (0, 0, 0))
                v.pump(RESEND_S)
            fo = fitting.result()["first_order"]
        recover(v)
        lead = fo["tau_s"] + fo["dead_time_s"]  # the response time the lead makes up for
        plan: list[tuple[str, float, Law]] = [
            ("station_lead", 9.0, station_law(MASK["vel"], lead_s=lead)),
            ("loss_lead", 9.0, station_law(MASK["vel"], stop_at_s=1.5, lead_s=lead)),
            ("ramp_ff", 10.0, ramp_ff),
            ("station_ff", 9.0, station_law(MASK["vel_accel"])),
            ("station_vel", 9.0, station_law(MASK["vel"])),
            ("accel", 8.0, accel_pulses),
            ("loss_ff", 9.0, station_law(MASK["vel_accel"], stop_at_s=1.5)),
            ("loss_vel", 9.0, station_law(MASK["vel"], stop_at_s=1.5)),
        ]
        for name, seconds, law in plan:
            print(f"{autopilot}: {name}", file=sys.stderr, flush=True)
            runs.append(fly(v, name, seconds, law))
            recover(v)
        v.command(
            176, 1, 9 if autopilot == "ardupilot" else 4, 0 if autopilot == "ardupilot" else 6
        )
    result: dict[str, Any] = {"lead_s": lead, "runs": {}}
    for run in runs:
        entry = summarize(run)
        if run.name == "step":
            entry["fit"] = fit_step(run)
        result["runs"][run.name] = entry
        result["runs"][run.name]["trace"] = _trace(run)
    return result


def _trace(run: Run) -> dict[str, list[float]]:
    t, vn, ts, cmd = _aligned(run)
    return {
        "t_s": t.round(3).tolist(),
        "v_north_mps": np.round(vn, 3).tolist(),
        "sent_t_s": ts.round(3).tolist(),
        "sent_v_north_mps": np.round(cmd, 3).tolist(),
    }


def plot(results: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ("step", "station_ff", "station_vel", "station_lead", "loss_ff", "loss_lead")
    fig, axes = plt.subplots(
        len(names), len(results), figsize=(6 * len(results), 2.4 * len(names)), squeeze=False
    )
    for col, (autopilot, res) in enumerate(results.items()):
        for row, name in enumerate(names):
            ax = axes[row][col]
            tr = res["runs"][name]["trace"]
            ax.step(
                tr["sent_t_s"], tr["sent_v_north_mps"], where="post", color="0.5", label="setpoint"
            )
            ax.plot(tr["t_s"], tr["v_north_mps"], label="reported (LOCAL_POSITION_NED)")
            if name == "step":
                fit = res["runs"]["step"]["fit"]["second_order"]
                title = (
                    f"{autopilot} {name}: ω {fit['omega_rad_s']:.1f} rad/s, "
                    f"ζ {fit['zeta']:.2f}, θ {fit['dead_time_s'] * 1e3:.0f} ms"
                )
                ax.set_title(title, fontsize=9)
            else:
                ax.set_title(
                    f"{autopilot} {name}: top {res['runs'][name]['top_speed_mps']:.2f} m/s",
                    fontsize=9,
                )
            ax.axhline(V_MAX, color="r", lw=0.6, ls=":")
            ax.set_ylabel("v north [m/s]")
            ax.grid(alpha=0.3)
        axes[-1][col].set_xlabel("t [s]")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--autopilot",
        nargs="+",
        choices=("ardupilot", "px4", "sim-ardupilot", "sim-px4"),
        default=["ardupilot", "px4"],
        help="real SITL, or sim-*: the project's simulated vehicle with that personality",
    )
    ap.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks/results/bench_autopilot_dynamics.json"
    )
    ap.add_argument(
        "--figure", type=Path, default=ROOT / "docs/figures/autopilot-velocity-response.png"
    )
    ap.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="an autopilot parameter for the run (e.g. GUID_OPTIONS=16, MPC_XY_VEL_I_ACC=2)",
    )
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if not args.inside:  # run the experiment in a private network namespace
        with PrivateNetwork() as net:
            argv = [*net.prefix, sys.executable, __file__, "--inside", *sys.argv[1:]]
            sys.exit(subprocess.run(argv, check=False).returncode)
    parameters = parse_parameter_items(args.param)
    results = {}
    with tempfile.TemporaryDirectory(prefix="dynamics-") as tmp:
        for autopilot in args.autopilot:
            results[autopilot] = experiment(autopilot, Path(tmp) / autopilot, parameters)
    plot(results, args.figure)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"machine": machine(), "parameters": parameters, **results}, indent=1)
    )
    for autopilot, res in results.items():
        fit = res["runs"]["step"]["fit"]
        fo, so = fit["first_order"], fit["second_order"]
        print(
            f"{autopilot}: velocity-only steps: first order K {fo['gain']:.3f} "
            f"τ {fo['tau_s']:.3f} s θ {fo['dead_time_s'] * 1e3:.0f} ms (rms {fo['rms_mps']:.3f});"
            f" second order ω {so['omega_rad_s']:.2f} rad/s ζ {so['zeta']:.2f} "
            f"θ {so['dead_time_s'] * 1e3:.0f} ms (rms {so['rms_mps']:.3f})"
        )
        for s in fit["steps"]:
            print(
                f"  step {s['from_mps']:.1f} -> {s['to_mps']:.1f}: "
                f"overshoot {100 * s['overshoot']:.1f} %, peak {s['peak_mps']:.3f}, "
                f"rise 10-90 {s['rise_10_90_s']:.2f} s, 10 % after {s['delay_10_s']:.2f} s"
            )
        for name, r in res["runs"].items():
            extra = ""
            if "speed_at_loss_mps" in r:
                extra = (
                    f"; at loss {r['speed_at_loss_mps']:.2f} m/s, then top "
                    f"{r['top_speed_after_loss_mps']:.2f} m/s, moving "
                    f"{r['moving_after_loss_s']:.1f} s, {r['distance_after_loss_m']:.2f} m"
                )
            print(
                f"  {name}: top speed {r['top_speed_mps']:.3f} m/s "
                f"(commanded ≤ {r['top_command_mps']:.2f}){extra}"
            )
    print(f"wrote {args.out} and {args.figure}")


if __name__ == "__main__":
    main()
