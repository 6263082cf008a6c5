"""Pre-flight parameters and signing as an operator meets them: a mission flown by the
station against simulated autopilots in a child process (127.0.0.1 only)."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.log.mcap_log import iter_channel_messages
from groundstation.runtime.records import TOPIC_PREFLIGHT
from groundstation.runtime.sitl import SitlProcess
from tests.runtime.conftest import fly, make_mission, mission_data, sitl

KEY = bytes([0x5A]) * 32
EPOCH_UNIX_S = 1420070400
GUIDED, LAND = 4, 9
WAIT_BOUND_S = 30.0


def test_a_mission_requiring_a_gcs_failsafe_refuses_a_vehicle_without_one(
    tmp_path: Path,
) -> None:
    data = mission_data("sitl-4.toml")
    data["parameters"] = {
        "ardupilot": {"FS_GCS_ENABLE": {"one_of": [5, 7]}, "GUID_TIMEOUT": {"max": 3.0}}
    }
    mission = make_mission(data)
    lines: list[str] = []
    with sitl(mission, configure=False) as proc:  # ArduCopter defaults
        _, summary = fly(mission, tmp_path / "flight.mcap", progress=lines.append)
        state = proc.state()
    assert not summary.completed
    assert summary.reason.startswith("pre-arm checks failed: ")
    for v in ("v1", "v2", "v3", "v4"):
        assert f"{v}: FS_GCS_ENABLE is 0 (off); the mission wants one of 5, 7" in summary.reason
    assert "GUID_TIMEOUT" not in summary.reason  # 3 s is within its rule
    assert not any(v["armed"] for v in state["vehicles"])
    # The operator saw what was read, once for the four vehicles, and why it matters.
    (report,) = [line for line in lines if "(ardupilot) parameters:" in line]
    assert report.startswith("v1, v2, v3, v4 (ardupilot) parameters: FS_GCS_ENABLE 0 (off)")
    assert any(line.startswith("warning: v1, v2, v3, v4: FS_GCS_ENABLE = 0") for line in lines)
    # And the log has a record per vehicle.
    records = [
        m.payload for m in iter_channel_messages(tmp_path / "flight.mcap", [TOPIC_PREFLIGHT])
    ]
    assert sorted(r["vehicle"] for r in records) == ["v1", "v2", "v3", "v4"]
    assert all(r["parameters"]["GUID_TIMEOUT"] == 3.0 for r in records)
    assert all(r["problems"] and r["signing"] is None for r in records)


class _Client:
    """Another ground station that sends to a vehicle's port: with or without the key."""

    def __init__(self, port: int, key: bytes | None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = port
        self.mav = mavlink2.MAVLink(None, srcSystem=254, srcComponent=190)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 5
            self.mav.signing.timestamp = int((time.time() - EPOCH_UNIX_S) * 100_000)

    def set_mode(self, sysid: int, mode: int) -> None:
        msg = mavlink2.MAVLink_command_long_message(sysid, 1, 176, 0, 1, mode, 0, 0, 0, 0, 0)
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.port))

    def close(self) -> None:
        self.sock.close()


def _wait_state(proc: SitlProcess, predicate: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
    """The simulator's state once ``predicate`` holds (the caller asserts what it
    shows); the bound only keeps a broken run from hanging, it is no timing check."""
    deadline = time.monotonic() + WAIT_BOUND_S
    while True:
        state = proc.state()
        if predicate(state) or time.monotonic() > deadline:
            return state
        threading.Event().wait(0.05)  # the simulator posts no event: poll its state


@pytest.mark.slow
def test_a_mission_that_installs_its_key_flies_signed_and_unsigned_commands_are_refused(
    tmp_path: Path,
) -> None:
    data = mission_data("sitl-4.toml", flock_s=3.0)
    data["signing"] = {"key_hex": KEY.hex(), "install": True}
    mission = make_mission(data)
    lines: list[str] = []
    with sitl(mission) as proc:  # the simulated vehicles start without a key
        _, summary = fly(mission, tmp_path / "flight.mcap", progress=lines.append)
        state = proc.state()
        assert summary.completed, summary.reason
        assert all(v.took_off for v in summary.vehicles)
        for v in state["vehicles"]:
            assert v["counts"]["signing_setups"] >= 1 and v["landed"] and not v["armed"]
        installed = [line for line in lines if "signing key installed" in line]
        assert len(installed) == 4 and not any("unsigned" in line for line in installed)
        records = list(iter_channel_messages(tmp_path / "flight.mcap", [TOPIC_PREFLIGHT]))
        assert all(m.payload["signing"]["unsigned_accepted"] is False for m in records)

        # Another station without the key cannot command them; one with it can.
        port = proc.layout.base_port
        unsigned, signed = _Client(port, None), _Client(port, KEY)
        try:
            rejected = state["vehicles"][0]["counts"]["signature_rejected"]
            unsigned.set_mode(1, GUIDED)
            after = _wait_state(
                proc, lambda s: s["vehicles"][0]["counts"]["signature_rejected"] > rejected
            )
            assert after["vehicles"][0]["counts"]["signature_rejected"] == rejected + 1
            assert after["vehicles"][0]["mode"] == "LAND"
            signed.set_mode(1, GUIDED)
            after = _wait_state(proc, lambda s: s["vehicles"][0]["mode"] == "GUIDED")
            assert after["vehicles"][0]["mode"] == "GUIDED"
        finally:
            unsigned.close()
            signed.close()


def test_px4_vehicles_are_refused_for_their_offboard_loss_action(lines: list[str]) -> None:
    data = mission_data("sitl-4.toml")
    for v in data["vehicles"]:
        v["autopilot"] = "px4"
    data["parameters"] = {
        "ardupilot": {"FS_GCS_ENABLE": 5},  # no ArduPilot vehicle: not asked
        "px4": {"COM_OBL_RC_ACT": {"one_of": [4, 5]}, "COM_OF_LOSS_T": {"max": 1.0}},
    }
    mission = make_mission(data)
    with sitl(mission, configure=False):  # PX4 defaults
        _, summary = fly(mission, progress=lines.append)
    assert not summary.completed
    for v in ("v1", "v2", "v3", "v4"):
        assert (
            f"{v}: COM_OBL_RC_ACT is 0 (Position mode); the mission wants one of 4, 5"
            in summary.reason
        )
    assert "FS_GCS_ENABLE" not in summary.reason and "COM_OF_LOSS_T" not in summary.reason
    (report,) = [line for line in lines if "(px4) parameters:" in line]
    assert "COM_DL_LOSS_T 10 s" in report and "MPC_XY_VEL_MAX 12 m/s" in report
