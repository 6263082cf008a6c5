"""Pre-arm catches a wrong world frame: no frame yet, or not where the mission expects."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from groundstation.geodesy import DEFAULT_WORLD_ORIGIN
from groundstation.safety import Action
from tests.safety.test_monitors import IDS, NOW, POSITIONS, grounded, on_ground, supervisor

STARTS = {v: np.array(POSITIONS[v][:2]) for v in IDS}


def _frameless(vehicle_id: str, **changes: object) -> object:
    view = grounded(vehicle_id, pose_age_s=None)
    telemetry = dataclasses.replace(view.telemetry, frame_known=False, **changes)
    return dataclasses.replace(view, telemetry=telemetry)


def test_vehicles_where_the_mission_expects_them_pass() -> None:
    sup = supervisor()
    assert sup.prearm(NOW, on_ground(), starts_enu_m=STARTS, start_tolerance_m=0.5) == []


def test_a_vehicle_that_stands_elsewhere_is_named_with_where_it_is_and_should_be() -> None:
    sup = supervisor()
    views = on_ground(v2=grounded("v2", position=(2.0, -1.2, 0.0)))
    problems = sup.prearm(NOW, views, starts_enu_m=STARTS, start_tolerance_m=1.0)
    assert problems == [
        "v2: at (2.00, -1.20) m in the world frame, 1.20 m from where the mission expects it "
        "(2.00, 0.00) m (start_tolerance_m = 1 m): it stands elsewhere, or its EKF origin is "
        "not where the world frame assumes"
    ]
    assert [(e.vehicle_id, e.kind, e.action) for e in sup.events()] == [
        ("v2", "prearm", Action.NONE)
    ]


def test_the_tolerance_is_horizontal_and_inclusive() -> None:
    sup = supervisor()
    views = on_ground(v2=grounded("v2", position=(2.0, -1.0, 0.5)))
    assert sup.prearm(NOW, views, starts_enu_m=STARTS, start_tolerance_m=1.0) == []
    assert len(sup.prearm(NOW, views, starts_enu_m=STARTS, start_tolerance_m=0.99)) == 1


def test_without_starts_nothing_is_compared() -> None:
    sup = supervisor()
    views = on_ground(v2=grounded("v2", position=(2.0, -3.0, 0.0)))
    assert sup.prearm(NOW, views) == []


@pytest.mark.parametrize(
    ("changes", "why"),
    [
        ({}, "no EKF origin reported yet (GPS_GLOBAL_ORIGIN)"),
        ({"ekf_origin": DEFAULT_WORLD_ORIGIN}, f"EKF origin {DEFAULT_WORLD_ORIGIN}, but no world"),
    ],
)
def test_a_vehicle_whose_frame_is_not_known_is_refused(changes: dict, why: str) -> None:
    sup = supervisor()
    views = on_ground(v3=_frameless("v3", **changes))  # type: ignore[arg-type]
    problems = sup.prearm(NOW, views, starts_enu_m=STARTS, start_tolerance_m=1.0)
    assert len(problems) == 1, problems  # the frame, not also "no pose"
    assert problems[0].startswith(f"v3: where it is in the world frame is not known: {why}")
    assert problems[0].endswith("the mission expects it at (0.00, 2.00) m")
