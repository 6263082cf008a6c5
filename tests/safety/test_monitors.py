"""The interlocks: each fires at its threshold and not before, once, escalates and latches."""

from __future__ import annotations

import ast
import dataclasses
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest

from bridges.base import FlightMode, Pose, Setpoint, SetpointKind, Telemetry
from groundstation.errors import GroundStationError
from groundstation.safety import (
    DEFAULT_ACTIONS,
    KINDS,
    Action,
    ControllerHealth,
    Geofence,
    InterlockConfig,
    InterlockEvent,
    KillRejected,
    SafetyError,
    SafetySupervisor,
    UnknownVehicle,
    VehicleLimits,
    VehicleView,
    choke,
)

NOW = 100.0
FENCE = Geofence.box((-5.0, -5.0), (5.0, 5.0), 0.25, 4.0)
IDS = ("v1", "v2", "v3")
# Far apart, inside the fence, at rest.
POSITIONS = {"v1": (0.0, 0.0, 1.5), "v2": (2.0, 0.0, 1.5), "v3": (0.0, 2.0, 1.5)}


def telemetry(
    vehicle_id: str,
    *,
    now_s: float = NOW,
    position: Sequence[float] | None = None,
    velocity: Sequence[float] = (0.0, 0.0, 0.0),
    pose_age_s: float | None = 0.0,
    battery: float | None = 0.9,
    heartbeat_age_s: float | None = 0.0,
    link_ok: bool = True,
    armed: bool = True,
    landed: bool = False,
) -> Telemetry:
    """A bridge snapshot; ``pose_age_s=None`` means no pose yet."""
    pose = None
    if pose_age_s is not None:
        pose = Pose(
            np.array(position if position is not None else POSITIONS[vehicle_id], dtype=float),
            np.array(velocity, dtype=float),
            now_s - pose_age_s,
            "test",
        )
    return Telemetry(
        vehicle_id=vehicle_id,
        pose=pose,
        mode=FlightMode.GUIDED,
        mode_name="GUIDED",
        armed=armed,
        landed=landed,
        ready=True,
        battery_fraction=battery,
        battery_voltage_v=None,
        last_heartbeat_s=None if heartbeat_age_s is None else now_s - heartbeat_age_s,
        link_ok=link_ok,
        setpoints_sent=0,
        max_setpoint_gap_s=0.0,
        time_s=now_s,
    )


def view(
    vehicle_id: str,
    *,
    now_s: float = NOW,
    flying: bool = True,
    result_age_s: float | None = 0.0,
    error: str | None = None,
    fallback_streak: int = 0,
    **telemetry_kwargs: object,
) -> VehicleView:
    """One vehicle's view; telemetry keywords go to :func:`telemetry`."""
    return VehicleView(
        telemetry=telemetry(vehicle_id, now_s=now_s, **telemetry_kwargs),  # type: ignore[arg-type]
        controller=ControllerHealth(
            last_result_s=None if result_age_s is None else now_s - result_age_s,
            error=error,
            fallback_streak=fallback_streak,
        ),
        flying=flying,
    )


def test_a_paused_flock_is_not_a_controller_failure_and_gets_a_fresh_timeout() -> None:
    sup = supervisor()
    timeout = CFG.controller_timeout_s
    t = NOW
    for _ in range(10):  # paused for 10 timeouts: the controllers idle by design
        paused = dataclasses.replace(
            view("v1", now_s=t, result_age_s=t - NOW + 1.0), controlled=False
        )
        assert "controller_failure" not in [
            k for _, k in kinds(sup.evaluate(t, healthy(t, v1=paused)))
        ]
        t += timeout
    # Resumed (the station forgets the last result): the timeout runs from now.
    resumed = view("v1", now_s=t, result_age_s=None)
    assert not sup.evaluate(t, healthy(t, v1=resumed))
    later = t + timeout - EPS
    assert not sup.evaluate(later, healthy(later, v1=view("v1", now_s=later, result_age_s=None)))
    late = t + timeout + EPS
    events = sup.evaluate(late, healthy(late, v1=view("v1", now_s=late, result_age_s=None)))
    assert kinds(events) == [("v1", "controller_failure")]


def healthy(now_s: float = NOW, **overrides: VehicleView) -> dict[str, VehicleView]:
    views = {v: view(v, now_s=now_s) for v in IDS}
    views.update(overrides)
    return views


def supervisor(config: InterlockConfig | None = None) -> SafetySupervisor:
    return SafetySupervisor(config or InterlockConfig(), FENCE, IDS)


def kinds(events: Sequence[InterlockEvent]) -> list[tuple[str | None, str]]:
    return [(e.vehicle_id, e.kind) for e in events]


# --------------------------------------------------------------------------- thresholds

CFG = InterlockConfig()
EPS = 1e-6

# (kind, view of v1 just inside the threshold, view just past it)
ThresholdCase = tuple[str, Callable[[], VehicleView], Callable[[], VehicleView]]
THRESHOLDS: list[ThresholdCase] = [
    (
        "pose_loss",
        lambda: view("v1", pose_age_s=CFG.pose_timeout_s),
        lambda: view("v1", pose_age_s=CFG.pose_timeout_s + EPS),
    ),
    ("pose_loss", lambda: view("v1"), lambda: view("v1", pose_age_s=None)),
    (
        "pose_loss",
        lambda: view("v1"),
        lambda: view("v1", position=(0.0, math.nan, 1.0)),
    ),
    (
        "link_loss",
        lambda: view("v1", heartbeat_age_s=CFG.link_timeout_s),
        lambda: view("v1", heartbeat_age_s=CFG.link_timeout_s + EPS),
    ),
    ("link_loss", lambda: view("v1"), lambda: view("v1", link_ok=False)),
    ("link_loss", lambda: view("v1"), lambda: view("v1", heartbeat_age_s=None)),
    (
        "battery_low",
        lambda: view("v1", battery=CFG.battery_low_fraction),
        lambda: view("v1", battery=CFG.battery_low_fraction - EPS),
    ),
    (
        "battery_critical",
        lambda: view("v1", battery=CFG.battery_critical_fraction),
        lambda: view("v1", battery=CFG.battery_critical_fraction - EPS),
    ),
    (
        "controller_failure",
        lambda: view("v1", result_age_s=CFG.controller_timeout_s),
        lambda: view("v1", result_age_s=CFG.controller_timeout_s + EPS),
    ),
    (
        "controller_failure",
        lambda: view("v1", fallback_streak=CFG.infeasible_limit - 1),
        lambda: view("v1", fallback_streak=CFG.infeasible_limit),
    ),
    ("controller_failure", lambda: view("v1"), lambda: view("v1", error="ZeroDivisionError: x")),
    (
        # Predicted p + v·1 s: 4.0 + 1.0 = 5.0 is on the wall, 4.0 + 1.0001 is past it.
        "geofence",
        lambda: view("v1", position=(4.0, 0.0, 2.0), velocity=(1.0, 0.0, 0.0)),
        lambda: view("v1", position=(4.0, 0.0, 2.0), velocity=(1.0001, 0.0, 0.0)),
    ),
    (
        "geofence",
        lambda: view("v1", position=(0.0, 0.0, 3.0), velocity=(0.0, 0.0, 1.0)),
        lambda: view("v1", position=(0.0, 0.0, 3.0), velocity=(0.0, 0.0, 1.0001)),
    ),
    (
        "geofence",
        lambda: view("v1", position=(0.0, 0.0, 0.75), velocity=(0.0, 0.0, -0.5)),
        lambda: view("v1", position=(0.0, 0.0, 0.75), velocity=(0.0, 0.0, -0.5001)),
    ),
]


@pytest.mark.parametrize(
    ("kind", "inside", "past"), THRESHOLDS, ids=[f"{c[0]}-{i}" for i, c in enumerate(THRESHOLDS)]
)
def test_each_monitor_fires_past_its_threshold_and_not_before(
    kind: str, inside: Callable[[], VehicleView], past: Callable[[], VehicleView]
) -> None:
    quiet = supervisor()
    assert [e for e in quiet.evaluate(NOW, healthy(v1=inside())) if e.kind == kind] == []

    loud = supervisor()
    events = loud.evaluate(NOW, healthy(v1=past()))
    assert kind in [e.kind for e in events]
    event = next(e for e in events if e.kind == kind)
    assert event.vehicle_id == "v1"
    assert event.action is DEFAULT_ACTIONS[kind]
    assert event.time_s == NOW
    assert event.detail.startswith("v1: ")
    assert loud.action("v1") >= DEFAULT_ACTIONS[kind]
    assert loud.action("v2") is Action.NONE
    assert loud.events() == tuple(events)


@pytest.mark.parametrize(
    ("distance", "fires"),
    [(CFG.min_separation_m + EPS, False), (CFG.min_separation_m, False), (0.42, True)],
)
def test_separation_fires_below_the_minimum_for_both_vehicles(distance: float, fires: bool) -> None:
    sup = supervisor()
    events = sup.evaluate(NOW, healthy(v2=view("v2", position=(distance, 0.0, 1.5))))
    if not fires:
        assert events == []
        return
    assert kinds(events) == [("v1", "separation"), ("v2", "separation")]
    assert events[0].detail == "v1: 0.42 m from v2 (min 0.50 m)"
    assert events[1].detail == "v2: 0.42 m from v1 (min 0.50 m)"
    assert sup.action("v1") is sup.action("v2") is Action.BRAKE
    assert sup.action("v3") is Action.NONE


def test_separation_names_the_closest_partner() -> None:
    sup = supervisor()
    events = sup.evaluate(
        NOW,
        healthy(v2=view("v2", position=(0.3, 0.0, 1.5)), v3=view("v3", position=(0.0, 0.45, 1.5))),
    )
    details = {e.vehicle_id: e.detail for e in events}
    assert details == {
        "v1": "v1: 0.30 m from v2 (min 0.50 m)",
        "v2": "v2: 0.30 m from v1 (min 0.50 m)",
        "v3": "v3: 0.45 m from v1 (min 0.50 m)",
    }


def test_separation_counts_airborne_vehicles_that_left_flock_control() -> None:
    # v2 is landing (not flying under flock control) but still in the air.
    close = view("v2", position=(0.3, 0.0, 1.5), flying=False)
    assert kinds(supervisor().evaluate(NOW, healthy(v2=close))) == [
        ("v1", "separation"),
        ("v2", "separation"),
    ]
    # On the ground, side by side, it is not a separation interlock.
    parked = {
        v: view(v, flying=False, armed=False, landed=True, position=(0.1 * i, 0.0, 0.0))
        for i, v in enumerate(IDS)
    }
    assert supervisor().evaluate(NOW, parked) == []


def test_separation_leaves_out_a_pose_older_than_the_pose_timeout() -> None:
    # v2's last pose is where it was, not where it is: it is in pose loss (its own
    # interlock), and a mate flying through the spot it left is no separation event
    # (braking for one carries the mate on, towards where v2 really went).
    stale = view("v2", position=(0.3, 0.0, 1.5), pose_age_s=CFG.pose_timeout_s + EPS)
    events = supervisor().evaluate(NOW, healthy(v2=stale))
    assert kinds(events) == [("v2", "pose_loss")]
    # At the timeout itself it still counts.
    aging = view("v2", position=(0.3, 0.0, 1.5), pose_age_s=CFG.pose_timeout_s)
    assert ("v1", "separation") in kinds(supervisor().evaluate(NOW, healthy(v2=aging)))


def test_detail_strings_carry_numbers_and_units() -> None:
    sup = supervisor()
    events = sup.evaluate(
        NOW,
        healthy(
            v1=view("v1", pose_age_s=0.73),
            v2=view("v2", heartbeat_age_s=2.4, battery=0.12),
            v3=view("v3", fallback_streak=12, result_age_s=0.8),
        ),
    )
    details = [e.detail for e in events]
    assert "v1: pose 0.73 s old (timeout 0.50 s)" in details
    assert "v2: no heartbeat for 2.40 s (timeout 2.00 s)" in details
    assert "v2: battery 12.0% (critical below 15.0%)" in details
    assert "v2: battery 12.0% (low below 30.0%)" in details
    assert (
        "v3: no controller result for 0.80 s (timeout 0.50 s); "
        "12 consecutive fallback steps (limit 10)" in details
    )


# --------------------------------------------------------------------------- reporting


def test_an_ongoing_condition_is_reported_once() -> None:
    sup = supervisor()
    for step in range(5):
        now = NOW + 0.1 * step
        events = sup.evaluate(now, healthy(now, v1=view("v1", now_s=now, link_ok=False)))
        assert kinds(events) == ([("v1", "link_loss")] if step == 0 else [])
    assert len(sup.events()) == 1
    assert sup.action("v1") is Action.LAND


def test_geofence_escalates_from_predicted_to_breached() -> None:
    sup = supervisor()
    heading_out = view("v1", position=(4.5, 0.0, 2.0), velocity=(1.0, 0.0, 0.0))
    first = sup.evaluate(NOW, healthy(v1=heading_out))
    assert [(e.kind, e.action) for e in first] == [("geofence", Action.BRAKE)]
    assert "predicted 0.50 m outside the fence in 1.0 s" in first[0].detail
    assert sup.action("v1") is Action.BRAKE
    # Still predicted outside: nothing new.
    assert sup.evaluate(NOW + 0.1, healthy(NOW + 0.1, v1=heading_out)) == []
    outside = view("v1", now_s=NOW + 0.2, position=(5.3, 0.0, 2.0), velocity=(0.5, 0.0, 0.0))
    second = sup.evaluate(NOW + 0.2, healthy(NOW + 0.2, v1=outside))
    assert [(e.kind, e.action) for e in second] == [("geofence", Action.LAND)]
    assert second[0].detail == "v1: 0.30 m outside the fence at (5.30, 0.00, 2.00) m"
    assert sup.action("v1") is Action.LAND
    # Back to only predicted: not a new event (it did not escalate), and still LAND.
    assert sup.evaluate(NOW + 0.3, healthy(NOW + 0.3, v1=heading_out)) == []
    assert sup.action("v1") is Action.LAND


def test_battery_escalates_from_low_to_critical_and_never_flickers() -> None:
    sup = supervisor()
    assert kinds(sup.evaluate(NOW, healthy(v1=view("v1", battery=0.25)))) == [("v1", "battery_low")]
    assert sup.action("v1") is Action.HOLD
    # A voltage-based fraction recovering a little under less load: not a new event.
    assert sup.evaluate(NOW + 0.1, healthy(NOW + 0.1, v1=view("v1", battery=0.31))) == []
    assert sup.evaluate(NOW + 0.2, healthy(NOW + 0.2, v1=view("v1", battery=0.29))) == []
    events = sup.evaluate(NOW + 0.3, healthy(NOW + 0.3, v1=view("v1", battery=0.10)))
    assert [(e.kind, e.action) for e in events] == [("battery_critical", Action.LAND)]
    assert sup.action("v1") is Action.LAND


def test_the_latched_action_only_rises_and_outlives_its_condition() -> None:
    sup = supervisor()
    sup.evaluate(NOW, healthy(v1=view("v1", pose_age_s=None)))
    assert sup.action("v1") is Action.LAND
    cause = sup.cause("v1")
    assert cause is not None and cause.kind == "pose_loss"
    # The pose comes back, then a milder interlock: the action stays LAND.
    assert sup.evaluate(NOW + 0.1, healthy(NOW + 0.1)) == []
    later = sup.evaluate(
        NOW + 0.2, healthy(NOW + 0.2, v1=view("v1", now_s=NOW + 0.2, error="boom"))
    )
    assert kinds(later) == [("v1", "controller_failure")]
    assert later[0].action is Action.BRAKE
    assert sup.action("v1") is Action.LAND
    assert sup.cause("v1") is cause


def test_a_condition_that_ends_and_starts_again_is_reported_again() -> None:
    sup = supervisor()
    close = {"v2": view("v2", position=(0.4, 0.0, 1.5))}
    assert len(sup.evaluate(NOW, healthy(**close))) == 2
    assert sup.evaluate(NOW + 0.1, healthy(NOW + 0.1)) == []
    assert len(sup.evaluate(NOW + 0.2, healthy(NOW + 0.2, **close))) == 2
    assert len(sup.events()) == 4


def test_vehicles_not_flying_are_checked_for_link_and_battery_only() -> None:
    grounded = view(
        "v1",
        flying=False,
        armed=False,
        landed=True,
        pose_age_s=None,
        result_age_s=None,
        error="never started",
        fallback_streak=99,
    )
    sup = supervisor()
    assert sup.evaluate(NOW, healthy(v1=grounded)) == []
    assert not sup.lost("v1")
    outside = view("v1", flying=False, landed=True, armed=False, position=(9.0, 9.0, 0.0))
    assert sup.evaluate(NOW, healthy(v1=outside)) == []
    weak = dataclasses.replace(grounded, telemetry=telemetry("v1", battery=0.1, link_ok=False))
    assert kinds(sup.evaluate(NOW + 0.1, healthy(NOW + 0.1, v1=weak))) == [
        ("v1", "link_loss"),
        ("v1", "battery_critical"),
        ("v1", "battery_low"),
    ]


def test_controller_without_any_result_is_timed_from_joining_the_flock() -> None:
    sup = supervisor()
    # Joins the flock at NOW with no result yet: not a failure yet.
    assert sup.evaluate(NOW, healthy(v1=view("v1", result_age_s=None))) == []
    later = NOW + CFG.controller_timeout_s
    assert sup.evaluate(later, healthy(later, v1=view("v1", now_s=later, result_age_s=None))) == []
    late = later + 0.1
    events = sup.evaluate(late, healthy(late, v1=view("v1", now_s=late, result_age_s=None)))
    assert kinds(events) == [("v1", "controller_failure")]
    assert "after joining the flock" in events[0].detail


def test_lost_follows_link_and_pose_but_the_action_stays_latched() -> None:
    sup = supervisor()
    sup.evaluate(NOW, healthy(v1=view("v1", link_ok=False), v2=view("v2", pose_age_s=1.0)))
    assert sup.lost("v1") and sup.lost("v2") and not sup.lost("v3")
    sup.evaluate(NOW + 0.1, healthy(NOW + 0.1))
    assert not sup.lost("v1") and not sup.lost("v2")
    assert sup.action("v1") is sup.action("v2") is Action.LAND


def test_a_missing_view_is_a_lost_link() -> None:
    sup = supervisor()
    views = healthy()
    del views["v3"]
    events = sup.evaluate(NOW, views)
    assert [(e.vehicle_id, e.kind, e.detail) for e in events] == [
        ("v3", "link_loss", "v3: no telemetry from its bridge")
    ]
    assert sup.lost("v3")


def test_configured_actions_replace_the_defaults() -> None:
    config = InterlockConfig(actions={"separation": Action.LAND, "geofence": Action.KILL})
    sup = supervisor(config)
    assert config.actions["link_loss"] is DEFAULT_ACTIONS["link_loss"]
    sup.evaluate(NOW, healthy(v2=view("v2", position=(0.1, 0.0, 1.5))))
    assert sup.action("v1") is Action.LAND
    sup.evaluate(NOW, healthy(v3=view("v3", position=(0.0, 7.0, 1.5))))
    assert sup.action("v3") is Action.KILL


def test_a_measured_breach_lands_even_if_predicted_breaches_only_hold() -> None:
    sup = supervisor(InterlockConfig(actions={"geofence": Action.HOLD}))
    predicted = sup.evaluate(NOW, healthy(v1=view("v1", position=(4.5, 0, 2), velocity=(1, 0, 0))))
    assert [e.action for e in predicted] == [Action.HOLD]
    outside = sup.evaluate(NOW, healthy(v1=view("v1", position=(5.5, 0.0, 2.0))))
    assert [e.action for e in outside] == [Action.LAND]


def test_no_fence_means_no_geofence_monitor() -> None:
    sup = SafetySupervisor(InterlockConfig(), None, IDS)
    assert sup.evaluate(NOW, healthy(v1=view("v1", position=(100.0, 0.0, 50.0)))) == []


def test_bad_calls_raise_project_errors() -> None:
    sup = supervisor()
    with pytest.raises(UnknownVehicle, match="v9"):
        sup.evaluate(NOW, {"v9": view("v9", position=(0.0, 0.0, 1.0))})
    with pytest.raises(SafetyError, match="carries telemetry of 'v2'"):
        sup.evaluate(NOW, {"v1": view("v2")})
    with pytest.raises(SafetyError, match="finite"):
        sup.evaluate(math.nan, healthy())
    with pytest.raises(UnknownVehicle):
        sup.action("v9")
    assert issubclass(SafetyError, GroundStationError)
    with pytest.raises(ValueError, match="duplicate"):
        SafetySupervisor(InterlockConfig(), FENCE, ["a", "a"])
    with pytest.raises(ValueError, match="at least one"):
        SafetySupervisor(InterlockConfig(), FENCE, [])


# --------------------------------------------------------------------------- operator


def test_estop_one_vehicle_lands_only_that_one() -> None:
    sup = supervisor()
    events = sup.estop(NOW, "v2")
    assert [(e.vehicle_id, e.kind, e.action) for e in events] == [("v2", "estop", Action.LAND)]
    assert [sup.action(v) for v in IDS] == [Action.NONE, Action.LAND, Action.NONE]
    assert events[0].detail == "operator emergency stop: LAND v2"


def test_estop_all_lands_the_whole_flock() -> None:
    sup = supervisor()
    events = sup.estop(NOW)
    assert [(e.vehicle_id, e.kind, e.action) for e in events] == [(None, "estop", Action.LAND)]
    assert all(sup.action(v) is Action.LAND for v in IDS)
    assert "all 3 vehicles" in events[0].detail
    # Repeated presses are recorded: they are operator commands.
    sup.estop(NOW + 1.0)
    assert len(sup.events()) == 2
    with pytest.raises(UnknownVehicle):
        sup.estop(NOW, "v9")


@pytest.mark.parametrize("delay_s", [0.0, 2.5, CFG.kill_confirm_s])
@pytest.mark.parametrize("target", ["v1", None])
def test_kill_needs_a_valid_token_within_the_window(delay_s: float, target: str | None) -> None:
    sup = supervisor()
    token = sup.request_kill(NOW, target)
    assert sup.events() == ()
    assert all(sup.action(v) is Action.NONE for v in IDS)
    events = sup.confirm_kill(NOW + delay_s, token)
    assert [(e.vehicle_id, e.kind, e.action) for e in events] == [(target, "kill", Action.KILL)]
    killed = IDS if target is None else (target,)
    assert all((sup.action(v) is Action.KILL) == (v in killed) for v in IDS)


def test_an_expired_kill_token_is_rejected() -> None:
    sup = supervisor()
    token = sup.request_kill(NOW, "v1")
    with pytest.raises(KillRejected, match=r"5\.10 s ago \(confirm within 5\.00 s\)") as info:
        sup.confirm_kill(NOW + CFG.kill_confirm_s + 0.1, token)
    assert info.value.token == token
    assert sup.action("v1") is Action.NONE
    # An expired token is spent, too.
    with pytest.raises(KillRejected, match="no such kill request"):
        sup.confirm_kill(NOW + 1.0, token)


def test_a_wrong_or_reused_kill_token_is_rejected() -> None:
    sup = supervisor()
    token = sup.request_kill(NOW, "v1")
    with pytest.raises(KillRejected, match="no such kill request"):
        sup.confirm_kill(NOW + 1.0, token + "x")
    sup.confirm_kill(NOW + 1.0, token)
    with pytest.raises(KillRejected):
        sup.confirm_kill(NOW + 1.5, token)
    assert [e.kind for e in sup.events()] == ["kill"]
    assert issubclass(KillRejected, SafetyError)


def test_a_kill_confirmed_before_its_request_is_rejected() -> None:
    sup = supervisor()
    token = sup.request_kill(NOW, "v1")
    with pytest.raises(KillRejected):
        sup.confirm_kill(NOW - 1.0, token)


def test_each_kill_request_gets_its_own_token() -> None:
    sup = supervisor()
    first, second = sup.request_kill(NOW, "v1"), sup.request_kill(NOW, "v2")
    assert first != second
    sup.confirm_kill(NOW + 1.0, second)
    assert sup.action("v2") is Action.KILL and sup.action("v1") is Action.NONE
    with pytest.raises(UnknownVehicle):
        sup.request_kill(NOW, "v9")


# --------------------------------------------------------------------------- setpoints

LIMITS = VehicleLimits(max_speed_mps=2.0, max_accel_mps2=3.0)
TOO_FAST = Setpoint(SetpointKind.VELOCITY, [3.0, 4.0, 0.0], [0.0, 0.0, 0.0])


def test_clamped_setpoints_are_reported_at_most_once_per_second() -> None:
    sup = supervisor()
    result = choke(TOO_FAST, LIMITS)
    first = sup.record_setpoint(NOW, "v1", result)
    assert [(e.kind, e.action) for e in first] == [("setpoint_clamped", Action.NONE)]
    assert first[0].detail == "v1: setpoint clamped: horizontal speed 5 m/s > 2 m/s"
    for step in range(1, 10):
        assert sup.record_setpoint(NOW + 0.1 * step, "v1", result) == []
    # Another vehicle has its own budget.
    assert len(sup.record_setpoint(NOW + 0.5, "v2", result)) == 1
    again = sup.record_setpoint(NOW + 1.0, "v1", result)
    assert len(again) == 1
    assert again[0].detail.endswith("(and 9 more since 1.0 s ago)")
    assert sup.action("v1") is Action.NONE


def test_a_replaced_setpoint_brakes_the_vehicle() -> None:
    sup = supervisor()
    nan = Setpoint(SetpointKind.VELOCITY, [math.nan, 0.0, 0.0], [0.0, 0.0, 0.0])
    events = sup.record_setpoint(NOW, "v3", choke(nan, LIMITS))
    assert [(e.kind, e.action) for e in events] == [("setpoint_replaced", Action.BRAKE)]
    assert "non-finite velocity_enu_mps" in events[0].detail
    assert sup.action("v3") is Action.BRAKE


def test_an_untouched_setpoint_is_not_an_event() -> None:
    sup = supervisor()
    assert sup.record_setpoint(NOW, "v1", choke(Setpoint.hover(), LIMITS)) == []
    with pytest.raises(UnknownVehicle):
        sup.record_setpoint(NOW, "v9", choke(Setpoint.hover(), LIMITS))


# --------------------------------------------------------------------------- prearm


def grounded(vehicle_id: str, **kwargs: object) -> VehicleView:
    x, y, _ = POSITIONS[vehicle_id]
    defaults: dict[str, object] = {
        "flying": False,
        "armed": False,
        "landed": True,
        "position": (x, y, 0.0),
    }
    defaults.update(kwargs)
    return view(vehicle_id, **defaults)  # type: ignore[arg-type]


def on_ground(**overrides: VehicleView) -> dict[str, VehicleView]:
    views = {v: grounded(v) for v in IDS}
    views.update(overrides)
    return views


def test_prearm_passes_a_ready_flock() -> None:
    sup = supervisor()
    assert sup.prearm(NOW, on_ground()) == []
    assert sup.events() == ()


@pytest.mark.parametrize(
    ("override", "problem"),
    [
        (grounded("v2", pose_age_s=None), "v2: no pose"),
        (grounded("v2", pose_age_s=0.8), "v2: pose 0.80 s old (max 0.50 s)"),
        (
            grounded("v2", position=(6.0, 0.0, 0.0)),
            "v2: 1.00 m outside the fence horizontally at (6.00, 0.00, 0.00) m",
        ),
        (
            grounded("v2", position=(2.0, 0.0, 4.5)),
            "v2: at 4.50 m, above the fence ceiling 4.00 m",
        ),
        (grounded("v2", battery=0.25), "v2: battery 25.0% (below the low threshold 30.0%)"),
        (grounded("v2", link_ok=False), "v2: link not ok: bridge reports the link down"),
        (
            grounded("v2", heartbeat_age_s=3.0),
            "v2: link not ok: no heartbeat for 3.00 s (timeout 2.00 s)",
        ),
        (grounded("v2", position=(0.3, 0.0, 0.0)), "v1 and v2: 0.30 m apart (min 0.50 m)"),
    ],
)
def test_prearm_lists_each_problem(override: VehicleView, problem: str) -> None:
    sup = supervisor()
    problems = sup.prearm(NOW, on_ground(v2=override))
    assert len(problems) == 1
    assert problems[0].startswith(problem)
    assert [(e.kind, e.action) for e in sup.events()] == [("prearm", Action.NONE)]


def test_prearm_lists_every_problem_at_once_and_records_each_once() -> None:
    sup = supervisor()
    views = on_ground(
        v1=grounded("v1", battery=0.2, link_ok=False),
        v3=grounded("v3", pose_age_s=None),
    )
    del views["v2"]
    problems = sup.prearm(NOW, views)
    assert [p.split(":")[0] for p in problems] == ["v1", "v1", "v2", "v3"]
    assert "v2: no telemetry" in problems
    assert len(sup.events()) == 4
    # Asking again (the ages in the texts change) records nothing new.
    assert len(sup.prearm(NOW + 0.5, views)) == 4
    assert len(sup.events()) == 4


def test_prearm_accepts_a_looser_pose_age() -> None:
    sup = supervisor()
    views = on_ground(v1=grounded("v1", pose_age_s=0.8))
    assert sup.prearm(NOW, views, max_pose_age_s=1.0) == []


def test_prearm_refuses_a_vehicle_with_a_latched_interlock() -> None:
    sup = supervisor()
    sup.estop(NOW, "v3")
    problems = sup.prearm(NOW, on_ground())
    assert len(problems) == 1
    assert problems[0].startswith("v3: interlock latched LAND (estop:")


# --------------------------------------------------------------------------- config


def test_default_actions_cover_every_kind() -> None:
    assert set(DEFAULT_ACTIONS) == set(KINDS)
    assert set(InterlockConfig().actions) == set(KINDS)
    assert DEFAULT_ACTIONS["kill"] is Action.KILL
    assert list(Action) == sorted(Action)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"pose_timeout_s": 0.0}, "pose_timeout_s"),
        ({"link_timeout_s": -1.0}, "link_timeout_s"),
        ({"controller_timeout_s": math.nan}, "controller_timeout_s"),
        ({"min_separation_m": math.inf}, "min_separation_m"),
        ({"kill_confirm_s": 0.0}, "kill_confirm_s"),
        ({"fence_lookahead_s": -0.1}, "fence_lookahead_s"),
        ({"infeasible_limit": 0}, "infeasible_limit"),
        ({"infeasible_limit": 2.5}, "infeasible_limit"),
        ({"battery_low_fraction": 0.1}, "must be above battery_critical_fraction"),
        ({"battery_low_fraction": 1.0}, "battery_low_fraction must be < 1"),
        ({"battery_critical_fraction": 0.0}, "battery_critical_fraction"),
        ({"actions": {"teleport": Action.LAND}}, "unknown kind 'teleport'"),
        ({"actions": {"geofence": 3}}, "must be an Action"),
        ({"actions": {"kill": Action.LAND}}, "KILL"),
    ],
)
def test_config_rejects_impossible_values(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        InterlockConfig(**kwargs)  # type: ignore[arg-type]


def test_config_allows_a_zero_lookahead() -> None:
    sup = supervisor(InterlockConfig(fence_lookahead_s=0.0))
    fast = view("v1", position=(4.9, 0.0, 2.0), velocity=(5.0, 0.0, 0.0))
    assert sup.evaluate(NOW, healthy(v1=fast)) == []


# --------------------------------------------------------------------------- layering

SAFETY_DIR = Path(__file__).resolve().parents[2] / "groundstation" / "safety"
FORBIDDEN = {"threading", "socket", "asyncio", "time", "textual", "pymavlink", "mcap", "cflib"}


@pytest.mark.parametrize("path", sorted(SAFETY_DIR.glob("*.py")), ids=lambda p: p.name)
def test_safety_is_pure_logic(path: Path) -> None:
    imported: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            imported.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            imported.add(node.module.split(".")[0])
    assert not imported & FORBIDDEN
    assert imported <= {"__future__", "bridges", "groundstation", "numpy"} | set(
        sys.stdlib_module_names
    )
