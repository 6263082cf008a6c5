"""The simulated Crazyflie: its CRTP endpoint and firmware behaviour, stepped by hand.

Packets are built here byte by byte from the layouts cflib 0.1.34 uses (commander.py,
high_level_commander.py, log.py, param.py, toc.py, supervisor.py), so a mismatch with
cflib shows up here as well as in the end-to-end bridge tests.
"""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from groundstation.errors import ConfigError
from sim.crazyflie import (
    COMMANDER_LEVEL_S,
    COMMANDER_SHUTDOWN_S,
    ESTOP_WATCHDOG_S,
    LOG_VARIABLES,
    PARAMS,
    PROTOCOL_VERSION,
    CrazyflieConfig,
    SimCrazyflie,
    execute_command,
    header,
    toc_crc32,
)

DT = 0.01
ROOT = Path(__file__).resolve().parents[2]

PORT_PARAM, PORT_MEM, PORT_LOG, PORT_LOC = 0x2, 0x4, 0x5, 0x6
PORT_GENERIC, PORT_HL, PORT_SUP, PORT_PLATFORM, PORT_LINK = 0x7, 0x8, 0x9, 0xD, 0xF


def pkt(port: int, channel: int, payload: bytes) -> bytes:
    return bytes([header(port, channel)]) + payload


def split(datagram: bytes) -> tuple[int, int, bytes]:
    return (datagram[0] >> 4) & 0xF, datagram[0] & 0x3, datagram[1:]


def replies(cf: SimCrazyflie, port: int, channel: int | None = None) -> list[bytes]:
    out = []
    for datagram in cf.pop_outgoing():
        p, c, data = split(datagram)
        if p == port and (channel is None or c == channel):
            out.append(data)
    return out


def run(cf: SimCrazyflie, seconds: float, every: bytes | None = None) -> None:
    """Step ``seconds`` of vehicle time, sending ``every`` (a setpoint) each step."""
    for _ in range(round(seconds / DT)):
        if every is not None:
            cf.receive(every)
        cf.step(DT)
        cf.pop_outgoing()


def arm(cf: SimCrazyflie) -> None:
    cf.receive(pkt(PORT_SUP, 1, bytes([0x01, 1])))
    assert replies(cf, PORT_SUP, 1) == [bytes([0x81, 1, 1])]


def takeoff(cf: SimCrazyflie, height: float, duration: float) -> None:
    cf.receive(pkt(PORT_HL, 0, struct.pack("<BBff?f", 7, 0, height, 0.0, True, duration)))


def velocity(vx: float, vy: float, vz: float, yawrate: float = 0.0) -> bytes:
    return pkt(PORT_GENERIC, 0, struct.pack("<Bffff", 8, vx, vy, vz, yawrate))


def test_link_and_platform_answer_cflibs_connection_probe() -> None:
    cf = SimCrazyflie(CrazyflieConfig())
    cf.receive(pkt(PORT_LINK, 1, b"\0"))
    (source,) = replies(cf, PORT_LINK, 1)
    assert source[:18] == b"Bitcraze Crazyflie"
    cf.receive(pkt(PORT_PLATFORM, 1, b"\0"))
    assert replies(cf, PORT_PLATFORM, 1) == [bytes([0, PROTOCOL_VERSION])]
    ping = struct.pack("<Bd", 0, 1234.5)
    cf.receive(pkt(PORT_LINK, 0, ping))
    assert replies(cf, PORT_LINK, 0) == [ping]
    cf.receive(b"\xff")  # the udp driver's scan probe
    assert cf.pop_outgoing() == [b"\xff"]
    cf.receive(pkt(PORT_MEM, 0, b"\x01"))
    assert replies(cf, PORT_MEM, 0) == [bytes([1, 0])]


@pytest.mark.parametrize(("port", "names"), [(PORT_LOG, LOG_VARIABLES), (PORT_PARAM, PARAMS)])
def test_toc_v2_lists_every_entry_with_a_crc_of_the_content(
    port: int, names: tuple[tuple[str, ...], ...]
) -> None:
    cf = SimCrazyflie(CrazyflieConfig())
    cf.receive(pkt(port, 0, b"\x03"))
    (info,) = replies(cf, port, 0)
    count, crc = struct.unpack("<HI", info[1:7])
    assert count == len(names)
    entries = []
    for index in range(count):
        cf.receive(pkt(port, 0, bytes([2]) + struct.pack("<H", index)))
        (item,) = replies(cf, port, 0)
        assert struct.unpack("<H", item[1:3])[0] == index
        group, name, rest = item[4:].split(b"\0")
        assert rest == b""
        entries.append((item[3], f"{group.decode()}.{name.decode()}"))
    assert [n for _, n in entries] == [entry[0] for entry in names]
    assert crc == toc_crc32(entries)


def test_log_block_streams_at_its_period_with_the_state_estimate() -> None:
    cf = SimCrazyflie(CrazyflieConfig(start_position_m=(1.5, -2.0, 0.0)))
    index = {name: i for i, (name, _) in enumerate(LOG_VARIABLES)}
    items = (
        b"".join(
            bytes([0x07]) + struct.pack("<H", index[n])
            for n in ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z")
        )
        + bytes([0x02])
        + struct.pack("<H", index["supervisor.info"])
    )
    cf.receive(pkt(PORT_LOG, 1, bytes([6, 7]) + items))  # create v2, block 7
    assert replies(cf, PORT_LOG, 1) == [bytes([6, 7, 0])]
    cf.receive(pkt(PORT_LOG, 1, bytes([3, 7, 5])))  # start, 50 ms
    assert replies(cf, PORT_LOG, 1) == [bytes([3, 7, 0])]
    data = []
    for _ in range(100):  # 1 s
        cf.step(DT)
        data += replies(cf, PORT_LOG, 2)
    assert 19 <= len(data) <= 21
    block, t0, t1, t2 = data[-1][:4]
    assert block == 7
    assert abs((t0 | t1 << 8 | t2 << 16) - 1000) <= 10  # ms since boot
    x, y, z, info = struct.unpack("<fffH", data[-1][4:])
    assert (x, y, z) == pytest.approx((1.5, -2.0, 0.0))
    assert info & 1  # can be armed


def test_log_block_errors_are_the_firmwares() -> None:
    cf = SimCrazyflie(CrazyflieConfig())
    floats = b"".join(bytes([0x07]) + struct.pack("<H", i) for i in range(7))  # 28 bytes
    cf.receive(pkt(PORT_LOG, 1, bytes([6, 1]) + floats))
    cf.receive(pkt(PORT_LOG, 1, bytes([6, 2, 0x07]) + struct.pack("<H", 999)))
    cf.receive(pkt(PORT_LOG, 1, bytes([3, 9, 10])))
    assert replies(cf, PORT_LOG, 1) == [bytes([6, 1, 7]), bytes([6, 2, 2]), bytes([3, 9, 2])]


def test_params_read_write_with_the_v2_status_byte() -> None:
    cf = SimCrazyflie(CrazyflieConfig())
    idx = [name for name, *_ in PARAMS].index("locSrv.extPosStdDev")
    cf.receive(pkt(PORT_PARAM, 1, struct.pack("<H", idx)))
    (read,) = replies(cf, PORT_PARAM, 1)
    assert read[:3] == struct.pack("<H", idx) + b"\0"
    assert struct.unpack("<f", read[3:])[0] == pytest.approx(0.01)
    cf.receive(pkt(PORT_PARAM, 2, struct.pack("<Hf", idx, 0.005)))
    (echo,) = replies(cf, PORT_PARAM, 2)
    assert struct.unpack("<Hf", echo) == (idx, pytest.approx(0.005))


def test_takeoff_stream_and_land_follow_the_commands() -> None:
    cf = SimCrazyflie(CrazyflieConfig())
    takeoff(cf, 0.5, 1.0)
    run(cf, 0.5)
    assert cf.snapshot().position_m[2] == 0.0  # not armed: the firmware ignores it
    arm(cf)
    takeoff(cf, 0.5, 1.0)
    run(cf, 1.5)
    state = cf.snapshot()
    assert state.position_m[2] == pytest.approx(0.5, abs=0.03)
    assert state.control == "high-level" and state.flying
    assert state.supervisor_info & (1 << 8)  # high-level control active
    run(cf, 1.0, every=velocity(0.4, 0.0, 0.0))
    state = cf.snapshot()
    assert state.control == "low-level"
    assert state.velocity_mps[0] == pytest.approx(0.4, abs=0.03)
    assert 0.25 < state.position_m[0] < 0.45
    cf.receive(pkt(PORT_GENERIC, 1, struct.pack("<BI", 0, 0)))  # notify setpoint stop
    cf.receive(pkt(PORT_HL, 0, struct.pack("<BBff?f", 8, 0, 0.0, 0.0, True, 1.0)))  # land
    run(cf, 2.0)
    state = cf.snapshot()
    assert state.position_m[2] == 0.0 and not state.flying
    assert state.stop_reason == "landed" and not state.crashed
    run(cf, 1.1)
    assert not cf.snapshot().armed  # disarms itself once down


def test_streamed_setpoints_override_the_high_level_commander_until_notify_stop() -> None:
    cf = SimCrazyflie(CrazyflieConfig())
    arm(cf)
    takeoff(cf, 0.5, 1.0)
    run(cf, 1.5)
    run(cf, 0.3, every=velocity(0.0, 0.5, 0.0))
    takeoff(cf, 1.5, 1.0)  # ignored: the stream has priority
    run(cf, 0.2, every=velocity(0.0, 0.0, 0.0))
    assert cf.snapshot().control == "low-level"
    cf.receive(pkt(PORT_GENERIC, 1, struct.pack("<BI", 0, 0)))
    run(cf, 3.0)  # no setpoints, but the high-level commander holds: no watchdog
    state = cf.snapshot()
    assert state.control == "high-level" and state.motors_on
    assert state.position_m[2] == pytest.approx(0.5, abs=0.05)


def test_commander_watchdog_levels_at_half_a_second_and_cuts_at_two() -> None:
    cf = SimCrazyflie(CrazyflieConfig())
    arm(cf)
    takeoff(cf, 0.6, 1.0)
    run(cf, 1.5)
    run(cf, 0.5, every=velocity(0.5, 0.0, 0.0))
    t_last = cf.snapshot().time_s
    levelled_at = cut_at = None
    for _ in range(300):
        cf.step(DT)
        state = cf.snapshot()
        if levelled_at is None and state.control == "level":
            levelled_at = state.time_s - t_last
        if cut_at is None and not state.motors_on:
            cut_at = state.time_s - t_last
            break
    assert levelled_at == pytest.approx(COMMANDER_LEVEL_S, abs=2 * DT)
    assert cut_at == pytest.approx(COMMANDER_SHUTDOWN_S, abs=2 * DT)
    assert cf.snapshot().stop_reason == "watchdog"
    run(cf, 1.0)
    state = cf.snapshot()
    assert state.position_m[2] == 0.0 and state.crashed  # it fell from its height


def test_emergency_stop_watchdog_locks_one_second_after_the_last_one() -> None:
    cf = SimCrazyflie(CrazyflieConfig())
    arm(cf)
    cf.receive(pkt(PORT_SUP, 1, bytes([0x04])))
    takeoff(cf, 0.5, 1.0)
    run(cf, ESTOP_WATCHDOG_S - 0.05)
    assert cf.snapshot().motors_on
    run(cf, 0.1)
    state = cf.snapshot()
    assert state.locked and not state.motors_on and not state.armed
    assert state.stop_reason == "emergency-stop watchdog"
    cf.receive(pkt(PORT_SUP, 1, bytes([0x01, 1])))
    assert replies(cf, PORT_SUP, 1) == [bytes([0x81, 0, 0])]  # locked: arming refused
    cf.reboot()
    arm(cf)


def test_emergency_stop_and_battery_gate_arming() -> None:
    cf = SimCrazyflie(CrazyflieConfig())
    cf.set_battery_voltage(3.1)
    cf.receive(pkt(PORT_SUP, 1, bytes([0x01, 1])))
    assert replies(cf, PORT_SUP, 1) == [bytes([0x81, 0, 0])]
    cf.set_battery_voltage(4.0)
    arm(cf)
    cf.receive(pkt(PORT_SUP, 1, bytes([0x03])))
    state = cf.snapshot()
    assert state.locked and not state.armed and state.stop_reason == "emergency stop"
    cf.receive(pkt(PORT_SUP, 0, bytes([0x0C])))
    (bits,) = replies(cf, PORT_SUP, 0)
    assert bits[0] == 0x8C and struct.unpack("<H", bits[1:])[0] & (1 << 6)


def test_battery_drains_only_fast_with_the_motors_on() -> None:
    cf = SimCrazyflie(CrazyflieConfig(battery_flight_s=100.0, battery_start_v=4.2))
    run(cf, 1.0)
    idle = 4.2 - cf.snapshot().battery_v
    arm(cf)
    takeoff(cf, 0.5, 1.0)
    run(cf, 1.0)
    flying = 4.2 - cf.snapshot().battery_v - idle
    assert flying == pytest.approx(1.2 / 100.0, rel=0.05)  # 1.2 V over 100 s of motors
    assert idle < flying / 10.0


def test_extpos_estimator_needs_external_positions() -> None:
    cf = SimCrazyflie(CrazyflieConfig(estimator="extpos"))
    cf.receive(pkt(PORT_SUP, 1, bytes([0x01, 1])))
    assert replies(cf, PORT_SUP, 1) == [bytes([0x81, 0, 0])]
    cf.receive(pkt(PORT_LOC, 0, struct.pack("<fff", 0.2, 0.1, 0.0)))
    assert cf.snapshot().estimate_m == pytest.approx((0.2, 0.1, 0.0))
    cf.receive(pkt(PORT_LOC, 0, struct.pack("<fff", math.nan, 0.0, 0.0)))
    assert cf.snapshot().counts.nonfinite_dropped == 1
    arm(cf)
    run(cf, 1.1)
    assert not cf.snapshot().supervisor_info & 1  # stale: can no longer be armed


def test_nonfinite_and_short_packets_are_dropped_and_counted() -> None:
    cf = SimCrazyflie(CrazyflieConfig())
    arm(cf)
    cf.receive(velocity(math.nan, 0.0, 0.0))
    cf.receive(pkt(PORT_GENERIC, 0, b"\x08\x00"))
    cf.receive(b"")
    counts = cf.snapshot().counts
    assert counts.nonfinite_dropped == 1 and counts.malformed == 2
    assert cf.snapshot().control == "idle"


def test_config_rejects_impossible_values() -> None:
    with pytest.raises(ConfigError, match="start_position_m"):
        CrazyflieConfig(start_position_m=(0.0, 0.0, 1.0))
    with pytest.raises(ConfigError, match="battery_start_v"):
        CrazyflieConfig(battery_start_v=5.0)


def test_stdin_commands_of_the_cli() -> None:
    commands = "cut cf2\nbattery cf1 3.7\nstate\ncut cf9\nquit\n"
    proc = subprocess.run(
        [sys.executable, "-m", "sim.crazyflie", "--count", "2", "--base-port", "0"],
        cwd=ROOT,
        input=commands,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("crazyflie cf1 udp://127.0.0.1:")
    assert lines[1].startswith("crazyflie cf2 udp://127.0.0.1:")
    assert lines[2] == "ready"
    answers = lines[3:]
    assert answers[0] == "ok cut cf2" and answers[1] == "ok battery cf1 3.7"
    state = json.loads(answers[2].removeprefix("ok state "))
    assert [c["link_cut"] for c in state["crazyflies"]] == [False, True]
    assert answers[3] == "error unknown vehicle cf9" and answers[4] == "ok quit"


def test_execute_command_rejects_bad_input() -> None:
    from sim.crazyflie import CrazyflieSimServer

    server = CrazyflieSimServer([CrazyflieConfig(name="a")], base_port=0)
    server.start()
    try:
        assert execute_command(server, "loss a 2")[0] == "error loss: must be in [0, 1], got 2.0"
        assert execute_command(server, "push a x 0 0")[0].startswith("error push: not a number")
        assert execute_command(server, "fly a")[0] == "error unknown command 'fly'"
    finally:
        server.stop()
