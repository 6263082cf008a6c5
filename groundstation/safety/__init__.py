"""The safety layer: the setpoint choke point, the geofence and the interlocks.

Pure logic (no threads, sockets or sleeping; time is a parameter). The runtime passes
every outgoing setpoint through :func:`choke`, reports the result to a
:class:`SafetySupervisor`, calls :meth:`SafetySupervisor.evaluate` every control
period and obeys :meth:`SafetySupervisor.action`.
"""

from groundstation.safety.choke import ChokeResult, VehicleLimits, choke, within_limits
from groundstation.safety.errors import KillRejected, SafetyError, UnknownVehicle
from groundstation.safety.fence import Geofence
from groundstation.safety.monitors import (
    DEFAULT_ACTIONS,
    KINDS,
    Action,
    ControllerHealth,
    InterlockConfig,
    InterlockEvent,
    SafetySupervisor,
    VehicleView,
)

__all__ = [
    "DEFAULT_ACTIONS",
    "KINDS",
    "Action",
    "ChokeResult",
    "ControllerHealth",
    "Geofence",
    "InterlockConfig",
    "InterlockEvent",
    "KillRejected",
    "SafetyError",
    "SafetySupervisor",
    "UnknownVehicle",
    "VehicleLimits",
    "VehicleView",
    "choke",
    "within_limits",
]
