"""The pure pre-flight parameter check: rules, messages, warnings against the flock."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridges.base import BridgeError, SigningSetup
from groundstation.control.params import FlockParams
from groundstation.safety.preflight import (
    REPORTED_PARAMETERS,
    ParameterRequirements,
    ParameterRule,
    PreflightReport,
    check_parameters,
    flock_warnings,
    parameters_to_read,
    preflight_report,
    read_report,
    report_lines,
    show_value,
)

# ArduCopter 4.7.0-dev SITL and PX4 v1.16.2 SIH, as read from the real stacks
# (docs/autopilots.md).
ARDUCOPTER = {
    "FS_GCS_ENABLE": 0.0,
    "FS_GCS_TIMEOUT": 5.0,
    "FS_OPTIONS": 16.0,
    "GUID_TIMEOUT": 3.0,
    "MAV_GCS_SYSID": 255.0,
    "FENCE_ENABLE": 0.0,
    "FENCE_TYPE": 7.0,
    "FENCE_ACTION": 1.0,
    "FENCE_ALT_MAX": 100.0,
    "FENCE_RADIUS": 150.0,
    "FENCE_MARGIN": 2.0,
    "WPNAV_SPEED": 1000.0,
    "WPNAV_ACCEL": 250.0,
    "WPNAV_SPEED_UP": 250.0,
    "WPNAV_SPEED_DN": 150.0,
    "PSC_JERK_XY": 5.0,
    "ANGLE_MAX": 3000.0,
}
PX4 = {
    "COM_OF_LOSS_T": 1.0,
    "COM_OBL_RC_ACT": 0.0,
    "NAV_DLL_ACT": 0.0,
    "COM_DL_LOSS_T": 10.0,
    "NAV_RCL_ACT": 2.0,
    "GF_ACTION": 2.0,
    "GF_MAX_HOR_DIST": 0.0,
    "GF_MAX_VER_DIST": 0.0,
    "MPC_XY_VEL_MAX": 12.0,
    "MPC_ACC_HOR": 3.0,
    "MPC_TILTMAX_AIR": 45.0,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
}
FLOCK = FlockParams(dim=2, max_speed_mps=1.0, max_accel_mps2=2.0, sample_time_s=0.1)


def test_every_reported_parameter_has_a_measured_default() -> None:
    assert set(REPORTED_PARAMETERS["ardupilot"]) == set(ARDUCOPTER)
    assert set(REPORTED_PARAMETERS["px4"]) == set(PX4)


@pytest.mark.parametrize(
    ("rule", "inside", "outside", "words"),
    [
        (ParameterRule("FS_GCS_ENABLE", equals=1), [1.0], [0.0, 5.0], "= 1"),
        (ParameterRule("FS_GCS_ENABLE", one_of=(4, 5)), [4.0, 5.0], [1.0, 0.0], "one of 4, 5"),
        (ParameterRule("GUID_TIMEOUT", maximum=3.0), [0.5, 3.0], [3.01, 10.0], "<= 3"),
        (ParameterRule("FENCE_ENABLE", minimum=1), [1.0, 2.0], [0.0], ">= 1"),
        (
            ParameterRule("COM_OF_LOSS_T", minimum=0.2, maximum=1.0),
            [0.2, 1.0],
            [0.1, 1.5],
            "in [0.2, 1]",
        ),
    ],
)
def test_rules(rule: ParameterRule, inside: list[float], outside: list[float], words: str) -> None:
    assert all(rule.allows(v) for v in inside)
    assert not any(rule.allows(v) for v in outside)
    assert rule.describe() == words


def test_values_compare_as_the_float32_the_autopilot_holds() -> None:
    read = float(np.float32(0.1))  # what PARAM_VALUE brings back for a parameter set to 0.1
    assert read != 0.1
    assert ParameterRule("COM_OF_LOSS_T", equals=0.1).allows(read)
    assert ParameterRule("COM_OF_LOSS_T", maximum=0.1).allows(read)
    assert ParameterRule("COM_OF_LOSS_T", minimum=0.1).allows(read)


@given(st.floats(-1e6, 1e6, allow_nan=False), st.floats(0.0, 1e3, allow_nan=False))
def test_bounds_hold_exactly_at_their_float32_ends(low: float, width: float) -> None:
    rule = ParameterRule("X", minimum=low, maximum=low + width)
    assert rule.allows(float(np.float32(low))) and rule.allows(float(np.float32(low + width)))
    assert not rule.allows(float(np.nextafter(np.float32(low), np.float32(-np.inf))))


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"equals": 1, "minimum": 0},
        {"equals": 1, "one_of": (1,)},
        {"minimum": 2, "maximum": 1},
        {"equals": math.nan},
        {"one_of": (1, math.inf)},
    ],
)
def test_malformed_rules_are_refused(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        ParameterRule("FS_GCS_ENABLE", **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["", "fs_gcs_enable", "SEVENTEEN_CHARS_X", "A-B"])
def test_malformed_names_are_refused(name: str) -> None:
    with pytest.raises(ValueError, match="parameter name"):
        ParameterRule(name, equals=1)


def test_a_broken_rule_names_vehicle_parameter_value_and_wish() -> None:
    rules = (
        ParameterRule("FS_GCS_ENABLE", equals=1),
        ParameterRule("GUID_TIMEOUT", maximum=3.0),
        ParameterRule("WPNAV_SPEED", minimum=200),
        ParameterRule("NO_SUCH_PARAM", equals=1),
    )
    problems = check_parameters("c1", "ardupilot", ARDUCOPTER, rules)
    assert [p.message for p in problems] == [
        "c1: FS_GCS_ENABLE is 0 (off); the mission wants = 1",
        "c1: NO_SUCH_PARAM was not read; the mission wants = 1",
    ]
    assert problems[0].value == 0.0 and problems[1].value is None


def test_values_are_shown_in_si_units_and_by_name() -> None:
    assert show_value("ardupilot", "WPNAV_SPEED", 1000.0) == "10 m/s"
    assert show_value("ardupilot", "WPNAV_ACCEL", 250.0) == "2.5 m/s²"
    assert show_value("ardupilot", "ANGLE_MAX", 3000.0) == "30°"
    assert show_value("ardupilot", "FS_GCS_ENABLE", 5.0) == "5 (LAND)"
    assert show_value("px4", "COM_OBL_RC_ACT", 4.0) == "4 (Land)"
    assert show_value("px4", "COM_OF_LOSS_T", 1.0) == "1 s"
    assert show_value("px4", "SOMETHING_ELSE", 3.5) == "3.5"


def test_arducopter_defaults_contradict_a_flock_flown_from_the_ground() -> None:
    warnings = flock_warnings("ardupilot", ARDUCOPTER, FLOCK, has_fence=True)
    joined = "\n".join(warnings)
    assert "FS_GCS_ENABLE = 0: no GCS failsafe" in joined
    assert "for GUID_TIMEOUT = 3 s" in joined
    assert "FENCE_ENABLE = 0" in joined
    # 2 m/s² at 5 m/s³ takes 0.4 s: four control periods of 0.1 s
    assert "PSC_JERK_XY = 5 m/s³" in joined and "0.4 s = 4 control periods" in joined
    # The defaults are fast enough: 10 m/s, 2.5 m/s², 30° (5.7 m/s²)
    assert "WPNAV_SPEED" not in joined and "WPNAV_ACCEL" not in joined
    assert "ANGLE_MAX" not in joined
    assert "FENCE_ENABLE" not in "\n".join(
        flock_warnings("ardupilot", ARDUCOPTER, FLOCK, has_fence=False)
    )


def test_slow_arducopter_limits_are_named_against_v_and_u() -> None:
    slow = dict(ARDUCOPTER, WPNAV_SPEED=50.0, WPNAV_ACCEL=100.0, ANGLE_MAX=500.0)
    joined = "\n".join(flock_warnings("ardupilot", slow, FLOCK, has_fence=False))
    assert "WPNAV_SPEED = 0.5 m/s is below v̄ = 1 m/s" in joined
    assert "WPNAV_ACCEL = 1 m/s² is below ū = 2 m/s²" in joined
    assert "ANGLE_MAX = 5° allows 0.86 m/s² horizontally, below ū = 2 m/s²" in joined


@pytest.mark.parametrize(("value", "says"), [(1.0, "RTL"), (3.0, "SmartRTL or RTL")])
def test_a_gcs_failsafe_that_flies_home_crosses_the_flock(value: float, says: str) -> None:
    values = dict(ARDUCOPTER, FS_GCS_ENABLE=value)
    joined = "\n".join(flock_warnings("ardupilot", values, FLOCK, has_fence=False))
    assert f"({says}): on a lost link the vehicle climbs to RTL_ALT" in joined
    land = dict(ARDUCOPTER, FS_GCS_ENABLE=5.0)
    assert "FS_GCS_ENABLE" not in "\n".join(
        flock_warnings("ardupilot", land, FLOCK, has_fence=False)
    )


def test_a_gcs_failsafe_watching_another_system_is_named() -> None:
    values = dict(ARDUCOPTER, FS_GCS_ENABLE=5.0, MAV_GCS_SYSID=250.0)
    joined = "\n".join(flock_warnings("ardupilot", values, FLOCK, has_fence=False))
    assert "MAV_GCS_SYSID = 250" in joined and "the station is system 255" in joined


def test_px4_defaults_and_limits() -> None:
    joined = "\n".join(flock_warnings("px4", PX4, FLOCK, has_fence=True))
    assert "COM_OBL_RC_ACT = 0 (Position mode)" in joined
    assert "GF_MAX_HOR_DIST = GF_MAX_VER_DIST = 0" in joined
    assert "MPC_XY_VEL_MAX" not in joined and "MPC_TILTMAX_AIR" not in joined
    slow = dict(PX4, COM_OBL_RC_ACT=4.0, MPC_XY_VEL_MAX=0.5, MPC_TILTMAX_AIR=5.0)
    joined = "\n".join(flock_warnings("px4", slow, FLOCK, has_fence=False))
    assert "COM_OBL_RC_ACT" not in joined
    assert "MPC_XY_VEL_MAX = 0.5 m/s is below v̄ = 1 m/s" in joined
    assert "MPC_TILTMAX_AIR = 5° allows 0.86 m/s²" in joined
    assert "Return" in "\n".join(
        flock_warnings("px4", dict(PX4, COM_OBL_RC_ACT=3.0), FLOCK, has_fence=False)
    )


def test_missing_values_are_not_judged() -> None:
    assert flock_warnings("ardupilot", {}, FLOCK, has_fence=True) == ()
    assert flock_warnings("px4", {}, FLOCK, has_fence=True) == ()


def test_required_parameters_are_read_after_the_reported_ones() -> None:
    rules = (ParameterRule("FS_GCS_ENABLE", equals=5), ParameterRule("RTL_ALT", maximum=500))
    names = parameters_to_read("ardupilot", rules)
    assert names[: len(REPORTED_PARAMETERS["ardupilot"])] == REPORTED_PARAMETERS["ardupilot"]
    assert names[-1] == "RTL_ALT" and names.count("FS_GCS_ENABLE") == 1


class _Source:
    def __init__(self, values: dict[str, float] | None, signing: SigningSetup | None = None):
        self.values = values
        self.asked: list[tuple[tuple[str, ...], float]] = []
        self._signing = signing

    def read_parameters(self, names: object, timeout_s: float) -> dict[str, float]:
        self.asked.append((tuple(names), timeout_s))  # type: ignore[arg-type]
        if self.values is None:
            raise BridgeError("c1", "link is closed")
        return {n: v for n, v in self.values.items() if n in names}  # type: ignore[operator]

    @property
    def signing_setup(self) -> SigningSetup | None:
        return self._signing


def test_read_report_asks_once_and_keeps_the_order_asked() -> None:
    source = _Source(dict(reversed(list(ARDUCOPTER.items()))))
    requirements = ParameterRequirements(
        ardupilot=(ParameterRule("FS_GCS_ENABLE", equals=1), ParameterRule("X_MISSING", equals=0)),
        read_timeout_s=2.5,
    )
    report = read_report("c1", "ardupilot", source, requirements, FLOCK, has_fence=False)
    ((names, timeout),) = source.asked
    assert timeout == 2.5 and names[-1] == "X_MISSING"
    assert list(report.values) == list(REPORTED_PARAMETERS["ardupilot"])
    assert report.missing == ("X_MISSING",)
    assert [p.name for p in report.problems] == ["FS_GCS_ENABLE", "X_MISSING"]
    assert "no PARAM_VALUE within 2.5 s" in report.problems[1].message
    with pytest.raises(TypeError):
        report.values["FS_GCS_ENABLE"] = 1.0  # type: ignore[index]


def test_a_failed_read_is_a_report_that_refuses_only_required_parameters() -> None:
    requirements = ParameterRequirements(ardupilot=(ParameterRule("FS_GCS_ENABLE", equals=1),))
    failed = read_report("c1", "ardupilot", _Source(None), requirements, FLOCK, has_fence=False)
    assert failed.error == "link is closed" and failed.values == {}
    assert [p.message for p in failed.problems] == [
        "c1: FS_GCS_ENABLE could not be read (link is closed); the mission wants = 1"
    ]
    none_required = read_report(
        "c1", "ardupilot", _Source(None), ParameterRequirements(), FLOCK, has_fence=False
    )
    assert none_required.problems == () and none_required.warnings == ()


def _report(vehicle: str, values: dict[str, float], **kw: object) -> PreflightReport:
    return preflight_report(
        vehicle,
        "ardupilot",
        values,
        tuple(ARDUCOPTER),
        (),
        FLOCK,
        has_fence=False,
        timeout_s=5.0,
        **kw,  # type: ignore[arg-type]
    )


def test_report_lines_group_vehicles_that_agree_and_say_each_warning_once() -> None:
    reports = [
        _report("c1", ARDUCOPTER),
        _report("c2", ARDUCOPTER),
        _report("c3", dict(ARDUCOPTER, FS_GCS_ENABLE=5.0)),
    ]
    lines = report_lines(reports)
    assert lines[0].startswith("c1, c2 (ardupilot) parameters: FS_GCS_ENABLE 0 (off), ")
    assert "WPNAV_SPEED 10 m/s" in lines[0] and "GUID_TIMEOUT 3 s" in lines[0]
    assert lines[1].startswith("c3 (ardupilot) parameters: FS_GCS_ENABLE 5 (LAND)")
    gcs = [line for line in lines if "no GCS failsafe" in line]
    assert gcs == [line for line in gcs if line.startswith("warning: c1, c2: FS_GCS_ENABLE = 0")]
    assert len(gcs) == 1
    jerk = [line for line in lines if "PSC_JERK_XY" in line and line.startswith("warning")]
    assert len(jerk) == 1 and jerk[0].startswith("warning: c1, c2, c3: ")


def test_report_lines_tell_what_signing_showed() -> None:
    usb = SigningSetup(confirmed_after_s=0.02, setup_messages=1, unsigned_accepted=True)
    radio = SigningSetup(confirmed_after_s=0.05, setup_messages=2, unsigned_accepted=False)
    lines = report_lines([_report("c1", {}, signing=usb), _report("c2", {}, signing=radio)])
    (c1,) = [line for line in lines if line.startswith("c1: signing")]
    (c2,) = [line for line in lines if line.startswith("c2: signing")]
    assert "0.02 s after SETUP_SIGNING" in c1 and "still obeys unsigned commands" in c1
    assert "unsigned" not in c2
    payload = _report("c1", {}, signing=usb).as_payload()
    assert payload["signing"] == {
        "confirmed_after_s": 0.02,
        "setup_messages": 1,
        "unsigned_accepted": True,
    }
