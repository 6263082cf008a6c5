"""The real-SITL launcher without the autopilots: finding the builds, the plan a mission
asks for, the relays' cut and restore, the frame counter, the private network."""

from __future__ import annotations

import copy
import dataclasses
import os
import socket
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.errors import ConfigError
from groundstation.geodesy import DEFAULT_WORLD_ORIGIN, geodetic_to_enu
from groundstation.missions import Mission, load_mission, mission_from_mapping
from groundstation.runtime.autopilot_sitl import (
    AutopilotNotFound,
    PrivateNetwork,
    _FrameCounter,
    _RelayHub,
    _TcpRelay,
    find_autopilot,
    fleet_plan,
    private_network_missing,
    sitl_mission,
)
from groundstation.runtime.sitl import mission_parameters

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "ardupilot-3.toml"


def _mission(edit: Any = None) -> Mission:
    data = tomllib.loads(EXAMPLE.read_text())
    if edit is not None:
        edit(data)
    return mission_from_mapping(copy.deepcopy(data), "<test>")


def test_a_missing_build_is_named_with_the_variable_and_the_path(tmp_path: Path) -> None:
    gone = tmp_path / "nowhere" / "arducopter"
    with pytest.raises(AutopilotNotFound, match=r"ARDUPILOT_SITL=.*does not exist") as e:
        find_autopilot("ardupilot", environ={"ARDUPILOT_SITL": str(gone)})
    assert e.value.path == gone
    with pytest.raises(AutopilotNotFound, match="PX4_SITL is not set") as e:
        find_autopilot("px4", environ={}, root=tmp_path / "project")
    assert e.value.path == (tmp_path / "shared" / "px4-sitl" / "bin" / "px4")
    exe = tmp_path / "bin" / "px4"
    exe.parent.mkdir()
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    with pytest.raises(AutopilotNotFound, match="rcS"):  # a binary without its etc/
        find_autopilot("px4", environ={"PX4_SITL": str(exe)})


def test_run_with_a_missing_build_says_what_is_missing_and_starts_nothing(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "groundstation", "run", str(EXAMPLE), "--sitl", "ardupilot"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "ARDUPILOT_SITL": str(tmp_path / "arducopter"), "COLUMNS": "200"},
        timeout=60,
    )
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "ArduCopter SITL not found" in proc.stderr and "ARDUPILOT_SITL" in proc.stderr
    assert "connected" not in proc.stdout


def test_the_plan_puts_each_instance_at_its_start_in_the_world_frame() -> None:
    mission = load_mission(EXAMPLE)
    plans = fleet_plan(mission, "ardupilot")
    assert [(p.vehicle_id, p.sysid, p.station_port) for p in plans] == [
        ("c1", 1, 5760),
        ("c2", 2, 5770),
        ("c3", 3, 5780),
    ]
    for plan, spec in zip(plans, mission.vehicles, strict=True):
        enu = geodetic_to_enu(plan.home, DEFAULT_WORLD_ORIGIN)
        np.testing.assert_allclose(enu[:2], spec.start_enu_m, atol=1e-6)
        assert abs(enu[2]) < 1e-3  # on the ground at the origin's altitude

    def elsewhere(data: dict[str, Any]) -> None:
        data["world"] = {"origin_lla": [47.397742, 8.545594, 489.4]}

    moved = fleet_plan(_mission(elsewhere), "ardupilot")
    assert abs(moved[0].home.latitude_deg - 47.397742) < 1e-9
    assert moved[1].home.longitude_deg > moved[0].home.longitude_deg  # c2 is 8 m east


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d["vehicles"][1].update(address="udpin:0.0.0.0:14541"), "vehicles[1].address"),
        (lambda d: d["vehicles"][2].update(address="tcp:127.0.0.1:5760"), "vehicles[2].address"),
        (lambda d: d["vehicles"][0].update(autopilot="px4"), "vehicles[0].autopilot"),
    ],
)
def test_a_mission_real_sitl_cannot_stand_in_for_is_refused_naming_the_key(
    edit: Any, key: str
) -> None:
    with pytest.raises(ConfigError) as e:
        fleet_plan(_mission(edit), "ardupilot")
    assert e.value.key == key


def test_sitl_vehicles_get_the_values_the_mission_requires() -> None:
    def rules(data: dict[str, Any]) -> None:
        data["parameters"]["ardupilot"].update(
            FS_GCS_ENABLE={"one_of": [5, 1]}, WPNAV_ACCEL={"min": 100, "max": 300}
        )

    values = mission_parameters(_mission(rules), "ardupilot")
    assert values == {
        "GUID_OPTIONS": 16.0,  # an exact value
        "GUID_TIMEOUT": 0.5,  # the one bound given
        "FS_GCS_ENABLE": 5.0,  # the first allowed
        "WPNAV_ACCEL": 200.0,  # between two bounds
    }
    assert mission_parameters(_mission(rules), "px4") == {}


def _frames(signed: bool, count: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    if signed:
        mav.signing.secret_key = bytes(range(32))
        mav.signing.link_id = 1
        mav.signing.timestamp = 1
        mav.signing.sign_outgoing = True
    return b"".join(
        mav.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0).pack(mav) for _ in range(count)
    )


def test_the_frame_counter_tells_signed_frames_in_a_stream_cut_anywhere() -> None:
    stream = _frames(False, 3) + _frames(True, 4) + _frames(False, 2)
    counter = _FrameCounter()
    for i in range(0, len(stream), 7):  # TCP delivers arbitrary pieces
        counter.feed(stream[i : i + 7])
    assert (counter.frames, counter.signed) == (9, 4)


def _read_exactly(sock: socket.socket, n: int, timeout_s: float = 5.0) -> bytes:
    sock.settimeout(timeout_s)
    out = b""
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        assert chunk, "closed"
        out += chunk
    return out


def _wait_until(cond: Callable[[], bool], bound_s: float = 30.0) -> None:
    """Until ``cond()`` holds (the relay posts no event); the bound only keeps a broken
    run from hanging."""
    deadline = time.monotonic() + bound_s
    while not cond():
        assert time.monotonic() < deadline, "never happened"
        threading.Event().wait(0.01)


def _nothing_arrives(sock: socket.socket, within_s: float = 0.3) -> bool:
    sock.settimeout(within_s)
    try:
        return sock.recv(100) == b""
    except TimeoutError:
        return True


def test_a_relay_passes_both_ways_cuts_both_ways_and_takes_a_new_station() -> None:
    autopilot = socket.create_server(("127.0.0.1", 0))
    upstream = socket.create_connection(autopilot.getsockname())
    vehicle, _ = autopilot.accept()
    probe = socket.create_server(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    hub = _RelayHub({"v1": _TcpRelay(port, upstream)})
    try:
        station = socket.create_connection(("127.0.0.1", port))
        station.sendall(b"up")
        assert _read_exactly(vehicle, 2) == b"up"
        vehicle.sendall(b"down")
        assert _read_exactly(station, 4) == b"down"
        hub.set_cut("v1", True)
        station.sendall(b"lost")
        vehicle.sendall(b"gone")
        assert _nothing_arrives(vehicle) and _nothing_arrives(station)
        hub.set_cut("v1", False)
        station.sendall(b"back")
        assert _read_exactly(vehicle, 4) == b"back"
        stats = hub.stats()["v1"]
        assert (stats.dropped_bytes, stats.to_vehicle_bytes, stats.to_station_bytes) == (8, 6, 4)
        # a second station replaces the first (a new flight on a fleet that stayed up)
        second = socket.create_connection(("127.0.0.1", port))
        _wait_until(lambda: hub.stats()["v1"].station_connections == 2)
        vehicle.sendall(b"hello")
        assert _read_exactly(second, 5) == b"hello"
        assert _nothing_arrives(station)  # closed by the relay
        second.close()
        station.close()
    finally:
        hub.close()
        vehicle.close()
        autopilot.close()


def test_a_private_network_is_loopback_only_and_its_own() -> None:
    reason = private_network_missing()
    if reason is not None:
        pytest.skip(reason)
    outside = socket.create_server(("127.0.0.1", 0))
    port = outside.getsockname()[1]
    try:
        with PrivateNetwork() as net:
            # the port taken out here is free in there, and loopback works in there
            code = (
                f"import socket; s = socket.create_server(('127.0.0.1', {port})); "
                f"c = socket.create_connection(('127.0.0.1', {port})); "
                "print(sorted(n for _, n in socket.if_nameindex()))"
            )
            r = net.run([sys.executable, "-c", code], capture_output=True, timeout=30)
            assert r.returncode == 0, r.stderr
            assert r.stdout.strip() == "['lo']"
    finally:
        outside.close()


@pytest.mark.parametrize(
    ("autopilot", "form"), [("ardupilot", "tcp:127.0.0.1:"), ("px4", "udpin:0.0.0.0:")]
)
def test_a_mission_for_simulated_vehicles_flies_on_real_sitl_at_the_same_ports(
    autopilot: str, form: str
) -> None:
    sim_mission = load_mission(ROOT / "examples" / "sitl-4.toml")
    ports = [int(v.address.rsplit(":", 1)[1]) for v in sim_mission.vehicles]
    if autopilot == "px4":
        sim_mission = dataclasses.replace(
            sim_mission,
            vehicles=tuple(dataclasses.replace(v, autopilot="px4") for v in sim_mission.vehicles),
        )
    moved = sitl_mission(sim_mission, autopilot)  # type: ignore[arg-type]
    assert [v.address for v in moved.vehicles] == [f"{form}{p}" for p in ports]
    plans = fleet_plan(sim_mission, autopilot)  # type: ignore[arg-type]
    assert [p.station_port for p in plans] == ports
    # An address of the SITL form already is kept as it is.
    assert sitl_mission(moved, autopilot).vehicles == moved.vehicles  # type: ignore[arg-type]
