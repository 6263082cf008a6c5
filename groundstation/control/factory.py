"""Build a flock controller by name."""

from __future__ import annotations

from typing import Literal

from groundstation.control.base import FlockController
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.solver import Backend
from groundstation.errors import ConfigError

ControllerName = Literal["dmpc", "centralized", "olfati-saber"]
CONTROLLERS: tuple[ControllerName, ...] = ("dmpc", "centralized", "olfati-saber")


def make_controller(
    name: str,
    flock: FlockParams,
    admm: AdmmParams,
    n_vehicles: int,
    *,
    backend: Backend = "daqp",
) -> FlockController:
    """A fresh controller of kind ``name`` for ``n_vehicles`` vehicles.

    Raises:
        ConfigError: For an unknown controller name (key ``controller``).
    """
    if name == "dmpc":
        from groundstation.control.dmpc import DmpcController

        return DmpcController(flock, admm, n_vehicles, backend=backend)
    if name == "centralized":
        from groundstation.control.centralized import CentralizedController

        return CentralizedController(flock, n_vehicles, backend=backend)
    if name == "olfati-saber":
        from groundstation.control.olfati_saber import OlfatiSaberController

        return OlfatiSaberController(flock)
    raise ConfigError("<arguments>", "controller", f"must be one of {', '.join(CONTROLLERS)}")
