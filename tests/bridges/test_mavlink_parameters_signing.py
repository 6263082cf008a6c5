"""MavlinkBridge reads parameters and installs its signing key, against the simulated
autopilot over UDP (and a fake vehicle that ignores SETUP_SIGNING, as PX4 v1.16 does)."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridges.base import BridgeError, CommandRejected, CommandTimeout, FlightMode, LinkLost
from bridges.mavlink import MavlinkBridge
from groundstation.runtime.sitl import free_udp_ports
from sim.mavlink_vehicle import ARDUCOPTER_PARAMETERS, SimFleet, VehicleConfig
from tests.bridges.test_mavlink_bridge import FakeVehicle

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
EPOCH_UNIX_S = 1420070400


@pytest.fixture
def fleet(request: pytest.FixtureRequest) -> Iterator[SimFleet]:
    config: dict[str, Any] = getattr(request, "param", {})
    with SimFleet([VehicleConfig(sysid=1, ready_after_s=0.0, **config)], base_port=0) as f:
        yield f


def _bridge(fleet: SimFleet, **options: Any) -> MavlinkBridge:
    port = fleet.addresses[0][1][1]
    options.setdefault("command_timeout_s", 0.2)
    return MavlinkBridge("v1", f"udpout:127.0.0.1:{port}", target_system=1, **options)


class OtherClient:
    """A second ground station on the vehicle's port: unsigned, or signed with a key."""

    def __init__(self, fleet: SimFleet, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = fleet.addresses[0][1][1]
        self.mav = mavlink2.MAVLink(None, srcSystem=254, srcComponent=190)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 3
            self.mav.signing.timestamp = int((time.time() - EPOCH_UNIX_S) * 100_000)

    def set_mode(self, custom_mode: int) -> int | None:
        """Send DO_SET_MODE; the ACK's result, or None if none came within 1 s."""
        msg = mavlink2.MAVLink_command_long_message(1, 1, 176, 0, 1, custom_mode, 0, 0, 0, 0, 0)
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.port))
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_ACK" and m.command == 176:
                    return int(m.result)
        return None

    def close(self) -> None:
        self.sock.close()


def test_read_parameters_gives_the_autopilots_values(fleet: SimFleet) -> None:
    with _bridge(fleet) as b:
        b.connect(5.0)
        names = [name for name, _, _ in ARDUCOPTER_PARAMETERS]
        values = b.read_parameters([*names, "GUID_TIMEOUT"], 5.0)
    assert list(values) == names  # each once, in the order asked
    assert values["FS_GCS_ENABLE"] == 0.0 and values["GUID_TIMEOUT"] == 3.0
    assert values["WPNAV_SPEED"] == 500.0  # the vehicle's own max_speed_mps, in cm/s


def test_an_unknown_parameter_is_given_up_after_its_retries() -> None:
    fake = FakeVehicle()  # answers no PARAM_REQUEST_READ, as for a name it does not have
    try:
        with MavlinkBridge(
            "v1",
            f"udpout:127.0.0.1:{fake.port}",
            target_system=1,
            command_timeout_s=0.2,
            command_retries=2,
        ) as b:
            b.connect(2.0)
            assert b.read_parameters(["NO_SUCH_PARAM"], 30.0) == {}
        asked = [
            m.param_id
            for _, m, _ in fake.received
            if m.get_type() == "PARAM_REQUEST_READ" and m.param_index == -1
        ]
        assert asked == ["NO_SUCH_PARAM"] * 3  # the first send and two retries, then no more
    finally:
        fake.close()


def test_read_parameters_refuses_bad_names_and_needs_a_link(fleet: SimFleet) -> None:
    b = _bridge(fleet)
    with pytest.raises(BridgeError, match="not connected"):
        b.read_parameters(["GUID_TIMEOUT"], 1.0)
    b.connect(5.0)
    try:
        for bad in ("", "A_NAME_OF_17_CHAR", "BAD NAME"):
            with pytest.raises(ValueError, match="parameter name"):
                b.read_parameters([bad], 1.0)
        with pytest.raises(ValueError, match="timeout"):
            b.read_parameters(["GUID_TIMEOUT"], 0.0)
        assert b.read_parameters([], 1.0) == {}
    finally:
        b.close()


def test_install_on_connect_then_only_signed_traffic_is_obeyed(fleet: SimFleet) -> None:
    with _bridge(fleet, signing_key=KEY, install_signing=True) as b:
        started_s = time.monotonic()  # the bridge's clock
        b.connect(5.0)
        setup = b.signing_setup
        assert setup is not None and setup.setup_messages >= 1
        assert 0.0 <= setup.confirmed_after_s <= time.monotonic() - started_s  # in connect
        assert setup.unsigned_accepted is False  # the simulated link is not a USB port
        (vehicle,) = fleet.state()
        assert vehicle.vehicle.counts.signing_setups >= 1
        # Everything the bridge sends is signed, and it verifies what comes back.
        b.set_mode(FlightMode.HOLD, 5.0)
        stats = b.stats()
        assert stats.signed_messages > 0 and stats.signature_errors == 0
        assert b.read_parameters(["GUID_TIMEOUT"], 2.0) == {"GUID_TIMEOUT": 3.0}

        unsigned, wrong, signed = OtherClient(fleet), OtherClient(fleet, OTHER_KEY), None
        try:
            rejected = fleet.state()[0].vehicle.counts.signature_rejected
            assert unsigned.set_mode(4) is None and wrong.set_mode(4) is None
            (after,) = fleet.state()
            assert after.vehicle.mode.name == "BRAKE"  # neither was obeyed
            assert after.vehicle.counts.signature_rejected == rejected + 2
            signed = OtherClient(fleet, KEY)
            assert signed.set_mode(4) == 0
            assert fleet.state()[0].vehicle.mode.name == "GUIDED"
        finally:
            for client in (unsigned, wrong, signed):
                if client is not None:
                    client.close()


def test_a_strict_bridge_says_why_a_vehicle_without_the_key_is_silent(fleet: SimFleet) -> None:
    b = _bridge(fleet, signing_key=KEY)
    with pytest.raises(LinkLost, match=r"unsigned messages were dropped.*install = true"):
        b.connect(1.5)
    b.close()


def test_a_vehicle_holding_another_key_refuses_the_new_one() -> None:
    # The vehicle sends to a fixed output (as ArduPilot's telemetry ports do): it never
    # obeys this station, so it would never learn its address.
    port = free_udp_ports(1)
    config = VehicleConfig(sysid=1, ready_after_s=0.0, signing_key=OTHER_KEY)
    with SimFleet([config], base_port=0, outputs=[("127.0.0.1", port)]):
        b = MavlinkBridge(
            "v1",
            f"udpin:127.0.0.1:{port}",
            target_system=1,
            signing_key=KEY,
            install_signing=True,
            command_timeout_s=0.2,
        )
        with pytest.raises(CommandTimeout, match="signed with another key: the vehicle holds"):
            b.connect(2.0)
        assert b.telemetry().link_ok is False  # the link was closed again
        b.close()
        strict = MavlinkBridge("v1", f"udpin:127.0.0.1:{port}", target_system=1, signing_key=KEY)
        with pytest.raises(LinkLost, match="signed with another key"):
            strict.connect(1.0)
        strict.close()


def test_installing_while_armed_is_refused(fleet: SimFleet) -> None:
    with _bridge(fleet, signing_key=KEY, install_signing=True) as b:
        b.connect(5.0)
        b.set_mode(FlightMode.GUIDED, 5.0)
        b.arm(5.0)
        with pytest.raises(CommandRejected, match="armed"):
            b.setup_signing(OTHER_KEY, 5.0)
        # The installed key stays in use on both sides.
        b.set_mode(FlightMode.HOLD, 5.0)


def test_a_vehicle_that_ignores_setup_signing_is_named() -> None:
    fake = FakeVehicle()  # answers commands, never signs: PX4 v1.16 measured the same
    try:
        b = MavlinkBridge(
            "p1",
            f"udpout:127.0.0.1:{fake.port}",
            target_system=1,
            signing_key=KEY,
            install_signing=True,
            command_timeout_s=0.2,
        )
        with pytest.raises(CommandTimeout, match=r"still sends unsigned.*ignored SETUP_SIGNING"):
            b.connect(30.0)
        b.close()
        # Sent like a command, with its retries, then given up (well before the 30 s).
        sent = [m for _, m, _ in fake.received if m.get_type() == "SETUP_SIGNING"]
        assert len(sent) == b.command_retries + 1
    finally:
        fake.close()


def test_a_link_that_still_obeys_unsigned_commands_is_reported() -> None:
    # Signs with the key yet obeys unsigned traffic too: ArduPilot's SERIAL0 (USB) does.
    fake = FakeVehicle(signing_key=KEY)
    fake.rx.signing.allow_unsigned_callback = lambda mav, msg_id: True
    try:
        with MavlinkBridge(
            "a1", f"udpout:127.0.0.1:{fake.port}", target_system=1, command_timeout_s=0.2
        ) as b:
            b.connect(2.0)
            setup = b.setup_signing(KEY, 2.0)
            assert setup.unsigned_accepted is True and b.signing_setup == setup
            probes = [
                raw
                for _, m, raw in fake.received
                if m.get_type() == "COMMAND_LONG" and m.command == 520
            ]
            assert probes and not any(raw[2] & mavlink2.MAVLINK_IFLAG_SIGNED for raw in probes)
            assert all(
                raw[2] & mavlink2.MAVLINK_IFLAG_SIGNED
                for _, m, raw in fake.received
                if m.get_type() == "SETUP_SIGNING"
            )
    finally:
        fake.close()


def test_install_signing_needs_a_key() -> None:
    with pytest.raises(ValueError, match="install_signing needs a signing_key"):
        MavlinkBridge("v1", "udpout:127.0.0.1:1", target_system=1, install_signing=True)


def test_px4_integers_are_read_bytewise_as_px4_sends_them() -> None:
    config = VehicleConfig(sysid=1, ready_after_s=0.0, autopilot="px4")
    names = ["COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DL_LOSS_T", "MPC_XY_VEL_MAX"]
    with SimFleet([config], base_port=0) as fleet:
        with _bridge(fleet, autopilot="px4") as px4:
            px4.connect(5.0)
            values = px4.read_parameters(names, 5.0)
        # The same bytes read as ArduPilot encodes them: the integer 10 as a float.
        with _bridge(fleet, autopilot="ardupilot") as cast:
            cast.connect(5.0)
            misread = cast.read_parameters(["COM_DL_LOSS_T"], 5.0)
    assert values == {
        "COM_OF_LOSS_T": 1.0,
        "COM_OBL_RC_ACT": 0.0,
        "COM_DL_LOSS_T": 10.0,
        "MPC_XY_VEL_MAX": 12.0,
    }
    assert 0.0 < misread["COM_DL_LOSS_T"] < 1e-40
