"""The Crazyflie vehicle bridge over cflib (radio, USB, or ``udp://`` to a simulator)."""

from __future__ import annotations

from bridges.crazyflie.bridge import CrazyflieBridge, default_crazyflie_factory, init_cflib_drivers
from bridges.crazyflie.codec import SupervisorState
from bridges.crazyflie.link import CrazyflieStats

__all__ = [
    "CrazyflieBridge",
    "CrazyflieStats",
    "SupervisorState",
    "default_crazyflie_factory",
    "init_cflib_drivers",
]
