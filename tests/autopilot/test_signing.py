"""MAVLink 2 signing with real ArduCopter SITL: the station installs the mission's key
(SETUP_SIGNING over the first, trusted link), all traffic is signed from then on, and
ArduCopter itself refuses an unsigned command."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from groundstation.missions import load_mission
from groundstation.runtime.autopilot_sitl import PrivateNetwork
from tests.autopilot.conftest import Fleet, fly, mission_file, require, start_fleet, wait_until

pytestmark = pytest.mark.autopilot

KEY = bytes(range(1, 33))
MAV_CMD_REQUEST_MESSAGE = 512
AUTOPILOT_VERSION = 148


def test_the_station_installs_its_key_and_arducopter_refuses_unsigned_commands(
    network: PrivateNetwork, tmp_path: Path
) -> None:
    require("ardupilot")

    def signed_pair(data: dict[str, Any]) -> None:
        data["vehicles"] = data["vehicles"][:2]
        data["signing"] = {"key_hex": KEY.hex(), "install": True}

    path = mission_file("ardupilot-3.toml", tmp_path, flock_s=2.0, edit=signed_pair)
    request = f"c1 {MAV_CMD_REQUEST_MESSAGE} {AUTOPILOT_VERSION} 0 0 0 0 0 0"
    with start_fleet(network, path, "ardupilot", tmp_path / "fleet") as process:
        fleet = Fleet(process, path, load_mission(path))
        # before the flight the vehicle has no key and answers anyone
        assert process.command(f"command {request}").endswith(" 0")
        flight = fly(network, str(path), log=tmp_path / "flight.mcap")
        assert flight.returncode == 0, flight.out + flight.err
        before = fleet.state()

        def heard(count: int) -> bool:
            now = fleet.state()
            return all(
                now[v]["report"]["messages"] >= before[v]["report"]["messages"] + count
                for v in before
            )

        wait_until(lambda: heard(40), 20.0, "40 more messages from each autopilot")
        after = fleet.state()
        for vid in before:
            relay = after[vid]["relay"]
            # the station's traffic: signed from the key's installation on (a handful
            # of frames before it, SETUP_SIGNING itself among them, are not)
            assert relay["station_frames"] > 100, relay
            unsigned = relay["station_frames"] - relay["station_frames_signed"]
            assert unsigned <= 10, relay
            # the autopilot's own: every message it sent since is signed
            new = after[vid]["report"]["messages"] - before[vid]["report"]["messages"]
            signed = (
                after[vid]["report"]["signed_messages"] - before[vid]["report"]["signed_messages"]
            )
            assert new > 0 and signed == new, (vid, new, signed)
        # ArduCopter itself drops an unsigned command: no COMMAND_ACK ...
        assert process.command(f"command {request}").endswith(" none")
        # ... and answers the same command signed with the key
        signed_request = request.replace("c1", f"c1 {KEY.hex()}", 1)
        assert process.command(f"signed-command {signed_request}").endswith(" 0")
