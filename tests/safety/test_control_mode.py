"""The ``control_mode`` interlock: a vehicle the station steers must obey its setpoints.

A vehicle in another mode than GUIDED (ArduCopter GUIDED, PX4 OFFBOARD) ignores the
station's setpoints: a PX4 left in AUTO.LOITER after its takeoff, a pilot's RC switch,
an autopilot failsafe. That is a fault (BRAKE: out of the flock, an obstacle for the
others), reported once per episode, and only for vehicles the station steers.
"""

from __future__ import annotations

import dataclasses

import pytest

from bridges.base import FlightMode
from groundstation.safety import DEFAULT_ACTIONS, Action, InterlockConfig, VehicleView
from tests.safety.test_monitors import NOW, healthy, kinds, supervisor, view


def steered(vehicle_id: str, mode: FlightMode, name: str, *, now_s: float = NOW) -> VehicleView:
    v = view(vehicle_id, now_s=now_s)
    tel = dataclasses.replace(v.telemetry, mode=mode, mode_name=name)
    return dataclasses.replace(v, telemetry=tel, steered=True)


def test_a_steered_vehicle_out_of_guided_trips_brake_once_per_episode() -> None:
    sup = supervisor()
    obeying = steered("v1", FlightMode.GUIDED, "OFFBOARD")
    assert sup.evaluate(NOW, healthy(v1=obeying)) == []
    loiter = steered("v1", FlightMode.HOLD, "AUTO.LOITER", now_s=NOW + 0.1)
    events = sup.evaluate(NOW + 0.1, healthy(NOW + 0.1, v1=loiter))
    assert kinds(events) == [("v1", "control_mode")]
    (event,) = events
    assert event.action is Action.BRAKE is DEFAULT_ACTIONS["control_mode"]
    assert "v1: in AUTO.LOITER, not in the mode that obeys setpoints" in event.detail
    assert sup.action("v1") is Action.BRAKE
    later = NOW + 0.2
    still = steered("v1", FlightMode.HOLD, "AUTO.LOITER", now_s=later)
    assert sup.evaluate(later, healthy(later, v1=still)) == []  # the same episode
    back = NOW + 0.3
    sup.evaluate(back, healthy(back, v1=steered("v1", FlightMode.GUIDED, "OFFBOARD", now_s=back)))
    again = NOW + 0.4
    rtl = steered("v1", FlightMode.OTHER, "RTL", now_s=again)
    assert kinds(sup.evaluate(again, healthy(again, v1=rtl))) == [("v1", "control_mode")]


@pytest.mark.parametrize(
    "who",
    [
        "not steered",  # the station asked for HOLD or LAND itself, or waits for GUIDED
        "not flying",  # on the ground, taking off
        "link lost",  # its mode is stale: the link-loss interlock speaks
    ],
)
def test_only_a_flying_steered_vehicle_with_a_link_is_checked(who: str) -> None:
    sup = supervisor()
    v = steered("v1", FlightMode.HOLD, "BRAKE")
    if who == "not steered":
        v = dataclasses.replace(v, steered=False)
    elif who == "not flying":
        v = dataclasses.replace(v, flying=False)
    else:
        v = dataclasses.replace(v, telemetry=dataclasses.replace(v.telemetry, link_ok=False))
    found = kinds(sup.evaluate(NOW, healthy(v1=v)))
    assert ("v1", "control_mode") not in found


def test_mode_timeout_gives_a_mode_flicker_time() -> None:
    sup = supervisor(InterlockConfig(mode_timeout_s=0.5))
    for t in (NOW, NOW + 0.5 - 1e-6):
        v = steered("v1", FlightMode.OTHER, "STABILIZE", now_s=t)
        assert sup.evaluate(t, healthy(t, v1=v)) == []
    t = NOW + 0.5
    events = sup.evaluate(t, healthy(t, v1=steered("v1", FlightMode.OTHER, "STABILIZE", now_s=t)))
    assert kinds(events) == [("v1", "control_mode")]
    assert "for 0.50 s (timeout 0.50 s)" in events[0].detail
    with pytest.raises(ValueError, match="mode_timeout_s"):
        InterlockConfig(mode_timeout_s=-1.0)
