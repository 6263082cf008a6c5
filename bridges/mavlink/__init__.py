"""The MAVLink vehicle bridge (ArduCopter, PX4) over pymavlink.

pymavlink picks its dialect once per process, at its first import, and speaks
MAVLink 1 unless ``MAVLINK20`` is set. This package therefore sets ``MAVLINK20=1`` and
``MAVLINK_DIALECT=ardupilotmega`` (unless already set) before anything in it imports
pymavlink, so that other pymavlink users in the process get MAVLink 2 as well. The
bridge does not depend on it: each connection gets its own parser/packer from
``pymavlink.dialects.v20.ardupilotmega``, whatever ``mavutil`` loaded, and
:func:`check_dialect` (run below) verifies that module is MAVLink 2.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")

from pymavlink.dialects.v20 import ardupilotmega as _mavlink2

from bridges.base import BridgeError


def check_dialect() -> None:
    """Raise if the dialect module the bridge packs and parses with is not MAVLink 2.

    Raises:
        BridgeError: If ``pymavlink.dialects.v20.ardupilotmega`` is not wire protocol 2.0.
    """
    if _mavlink2.WIRE_PROTOCOL_VERSION != "2.0":
        raise BridgeError("<mavlink>", f"pymavlink dialect is {_mavlink2.WIRE_PROTOCOL_VERSION}")


check_dialect()

from bridges.mavlink.bridge import MavlinkBridge  # noqa: E402
from bridges.mavlink.link import MavlinkStats  # noqa: E402

__all__ = ["MavlinkBridge", "MavlinkStats", "check_dialect"]
