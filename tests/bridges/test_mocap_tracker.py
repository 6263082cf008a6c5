"""The mocap core, driven frame by frame: transform, velocity filter, tracker, monitors."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridges.mocap import (
    MocapConfig,
    MocapTracker,
    RawBody,
    RawFrame,
    RigidTransform,
    VelocityFilter,
    yaw_of,
)
from groundstation.errors import ConfigError

RATE = 100.0
DT = 1.0 / RATE
angles = st.floats(-math.pi, math.pi, allow_nan=False)
coords = st.floats(-20.0, 20.0, allow_nan=False)


def frame(
    t: float,
    bodies: Mapping[str, Sequence[float]],
    *,
    number: int | None = None,
    latency: float | None = None,
    quaternions: Mapping[str, Sequence[float]] | None = None,
) -> RawFrame:
    raw = tuple(
        RawBody(
            name, np.asarray(p, dtype=float), None if quaternions is None else quaternions.get(name)
        )
        for name, p in bodies.items()
    )
    return RawFrame(t, raw, frame_number=number, latency_s=latency)


def config(**overrides: object) -> MocapConfig:
    values: dict[str, object] = {"bodies": {"a": "va", "b": "vb"}, "reacquire_frames": 3}
    values.update(overrides)
    return MocapConfig(**values)  # type: ignore[arg-type]


def feed(
    tracker: MocapTracker,
    t0: float,
    steps: int,
    bodies: Callable[[float], Mapping[str, Sequence[float]]],
) -> float:
    t = t0
    for _ in range(steps):
        tracker.update(frame(t, bodies(t)))
        t += DT
    return t


# ---- transform ----------------------------------------------------------------------


@settings(max_examples=50)
@given(
    st.tuples(angles, angles, angles),
    st.tuples(coords, coords, coords),
    st.tuples(coords, coords, coords),
)
def test_transform_round_trips_and_composes(
    euler: tuple[float, float, float], t: tuple[float, ...], p: tuple[float, ...]
) -> None:
    roll, pitch, yaw = euler
    q = np.array(
        [
            math.cos(roll / 2) * math.cos(pitch / 2) * math.cos(yaw / 2)
            + math.sin(roll / 2) * math.sin(pitch / 2) * math.sin(yaw / 2),
            math.sin(roll / 2) * math.cos(pitch / 2) * math.cos(yaw / 2)
            - math.cos(roll / 2) * math.sin(pitch / 2) * math.sin(yaw / 2),
            math.cos(roll / 2) * math.sin(pitch / 2) * math.cos(yaw / 2)
            + math.sin(roll / 2) * math.cos(pitch / 2) * math.sin(yaw / 2),
            math.cos(roll / 2) * math.cos(pitch / 2) * math.sin(yaw / 2)
            - math.sin(roll / 2) * math.sin(pitch / 2) * math.cos(yaw / 2),
        ]
    )
    transform = RigidTransform.from_quaternion(q, t)
    world = transform.apply_point(p)
    np.testing.assert_allclose(transform.inverse().apply_point(world), p, atol=1e-9)
    identity = transform.compose(transform.inverse())
    np.testing.assert_allclose(identity.rotation, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(identity.translation_m, 0.0, atol=1e-9)
    # Distances are preserved: it is rigid.
    other = np.array(p) + 1.0
    assert np.linalg.norm(transform.apply_point(other) - world) == pytest.approx(math.sqrt(3))


@given(angles, angles)
def test_yaw_of_a_body_turns_with_the_frame(frame_yaw: float, body_yaw: float) -> None:
    transform = RigidTransform.from_yaw(frame_yaw, (1.0, 2.0, 0.0))
    q_body = [math.cos(body_yaw / 2), 0.0, 0.0, math.sin(body_yaw / 2)]
    world_yaw = yaw_of(transform.apply_quaternion(q_body))
    diff = (world_yaw - (frame_yaw + body_yaw) + math.pi) % (2 * math.pi) - math.pi
    assert abs(diff) < 1e-9


def test_y_up_frames_become_z_up() -> None:
    transform = RigidTransform.y_up((0.0, 0.0, 0.1))
    np.testing.assert_allclose(transform.apply_point([1.0, 2.0, 3.0]), [1.0, -3.0, 2.1])
    np.testing.assert_allclose(transform.apply_vector([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0])


@pytest.mark.parametrize(
    "rotation",
    [np.diag([1.0, 1.0, -1.0]), np.eye(3) * 2.0, np.full((3, 3), math.nan), np.eye(2)],
)
def test_transform_rejects_what_is_not_a_rotation(rotation: np.ndarray) -> None:
    with pytest.raises(ValueError):
        RigidTransform(rotation, np.zeros(3))


def test_transform_arrays_are_read_only() -> None:
    transform = RigidTransform.identity()
    with pytest.raises(ValueError):
        transform.rotation[0, 0] = 2.0


# ---- velocity filter ------------------------------------------------------------------


def test_filter_velocity_beats_a_finite_difference_on_noisy_positions() -> None:
    rng = np.random.default_rng(1)
    filt = VelocityFilter(accel_noise_mps2=1.0, position_noise_m=0.002)
    v_true = np.array([0.5, -0.3, 0.1])
    estimates, differences, previous = [], [], None
    for k in range(300):
        t = k * DT
        z = v_true * t + rng.normal(0.0, 0.001, 3)  # 1 mm: a good mocap
        filt.update(z, t)
        if previous is not None:
            differences.append((z - previous) / DT)
        previous = z
        if k >= 200:
            estimates.append(filt.velocity_mps)
    err_filter = np.sqrt(np.mean((np.array(estimates) - v_true) ** 2))
    err_diff = np.sqrt(np.mean((np.array(differences[200:]) - v_true) ** 2))
    assert err_filter < 0.05
    assert err_filter < err_diff / 3.0
    np.testing.assert_allclose(filt.predict_position(3.0), v_true * 3.0, atol=0.02)


def test_filter_rejects_bad_noise() -> None:
    with pytest.raises(ValueError):
        VelocityFilter(0.0, 0.01)


# ---- tracker ------------------------------------------------------------------------


def test_mapping_transform_and_reacquire_frames() -> None:
    tracker = MocapTracker(config(transform=RigidTransform.y_up()))
    for k in range(3):
        assert "va" not in tracker.poses()
        tracker.update(frame(k * DT, {"a": [1.0, 2.0, 3.0], "intruder": [0.0, 0.0, 0.0]}))
    pose = tracker.poses()["va"]
    np.testing.assert_allclose(pose.position_enu_m, [1.0, -3.0, 2.0])
    assert pose.source == "mocap" and pose.time_s == pytest.approx(2 * DT)
    counts = tracker.counts()
    assert counts.unknown_bodies == 3 and counts.unknown_names == ("intruder",)
    assert set(tracker.poses()) == {"va"}  # the unknown body went to no vehicle


def test_velocity_of_a_moving_body() -> None:
    tracker = MocapTracker(config())
    feed(tracker, 0.0, 100, lambda t: {"a": [0.8 * t, 1.0, 1.0 - 0.2 * t]})
    np.testing.assert_allclose(tracker.poses()["va"].velocity_enu_mps, [0.8, 0.0, -0.2], atol=0.02)


def test_nan_samples_are_rejected_and_the_last_pose_kept() -> None:
    tracker = MocapTracker(config())
    t = feed(tracker, 0.0, 5, lambda t: {"a": [0.0, 0.0, 1.0]})
    before = tracker.poses()["va"]
    tracker.update(frame(t, {"a": [math.nan, 0.0, 1.0]}))
    tracker.update(
        frame(t + DT, {"a": [0.0, 0.0, 1.0]}, quaternions={"a": [math.nan, 0.0, 0.0, 0.0]})
    )
    assert tracker.poses()["va"] is before
    assert tracker.counts().nan_rejected == 2
    assert tracker.statuses(t + DT)["va"].nan_rejected == 2


def test_swapped_names_are_rejected_by_the_gate() -> None:
    tracker = MocapTracker(config())
    place = {"a": [0.0, 0.0, 1.0], "b": [1.0, 0.0, 1.0]}
    t = feed(tracker, 0.0, 10, lambda t: place)
    for _ in range(3):  # the system mixes up the names for three frames
        tracker.update(frame(t, {"a": place["b"], "b": place["a"]}))
        t += DT
    poses = tracker.poses()
    np.testing.assert_allclose(poses["va"].position_enu_m, place["a"])
    np.testing.assert_allclose(poses["vb"].position_enu_m, place["b"])
    assert tracker.counts().jump_rejected == 6
    tracker.update(frame(t, place))
    assert tracker.poses()["va"].time_s == pytest.approx(t)  # right names: accepted again


def test_a_swap_longer_than_the_dropout_timeout_never_hands_over_a_track() -> None:
    # Two bodies 0.3 m apart (inside the reacquisition radius once a track is lost):
    # the names are mixed up for 0.2 s, twice the dropout timeout.
    tracker = MocapTracker(config(dropout_timeout_s=0.1))
    place = {"a": [0.0, 0.0, 1.0], "b": [0.3, 0.0, 1.0]}
    t = feed(tracker, 0.0, 20, lambda t: place)
    for _ in range(20):
        tracker.update(frame(t, {"a": place["b"], "b": place["a"]}))
        tracker.check(t)
        t += DT
        for vehicle, body in (("va", "a"), ("vb", "b")):
            pose = tracker.poses()[vehicle]
            np.testing.assert_allclose(pose.position_enu_m, place[body])  # never the other's
            assert np.linalg.norm(pose.velocity_enu_mps) < 0.05
    assert not tracker.statuses(t)["va"].tracking  # lost: the pose-loss interlock's case
    t = feed(tracker, t, 5, lambda t: place)  # right names again: taken back
    assert tracker.statuses(t)["va"].tracking and tracker.statuses(t)["vb"].tracking
    np.testing.assert_allclose(tracker.poses()["va"].position_enu_m, place["a"])


def test_a_name_twice_in_one_frame_is_dropped() -> None:
    tracker = MocapTracker(config())
    raw = (RawBody("a", np.zeros(3)), RawBody("a", np.ones(3)))
    tracker.update(RawFrame(0.0, raw))
    assert tracker.counts().duplicate_names == 2 and tracker.poses() == {}


def test_dropout_of_one_body_is_reported_and_recovered() -> None:
    cfg = config(window_s=0.2, dropout_timeout_s=0.05)
    tracker = MocapTracker(cfg)
    both = {"a": [0.0, 0.0, 1.0], "b": [1.0, 0.0, 1.0]}
    warnings = []
    t = 0.0
    for k in range(60):
        bodies = both if not 30 <= k < 45 else {"a": both["a"]}
        tracker.update(frame(t, bodies))
        warnings += tracker.check(t)
        if k == 40:
            statuses = tracker.statuses(t)
            assert statuses["vb"].dropped_out and not statuses["va"].dropped_out
            assert ("dropout", "vb") in tracker.active_warnings
        t += DT
    kinds = [(w.kind, w.subject, w.active) for w in warnings]
    assert kinds == [("dropout", "vb", True), ("dropout", "vb", False)]
    assert tracker.counts().reacquisitions == 1
    assert not tracker.statuses(t)["vb"].dropped_out


def test_a_body_reappearing_far_away_is_not_taken_back_at_once() -> None:
    cfg = config(dropout_timeout_s=0.05, max_speed_mps=1.0, gate_m=0.1)
    tracker = MocapTracker(cfg)
    t = feed(tracker, 0.0, 10, lambda t: {"a": [0.0, 0.0, 1.0]})
    t += 0.2  # gone for 0.2 s: it can be at most 0.1 + 1.0 × 0.2 m away
    for _ in range(5):
        tracker.update(frame(t, {"a": [2.0, 0.0, 1.0]}))  # e.g. another vehicle's marker set
        t += DT
    assert tracker.poses()["va"].position_enu_m[0] == 0.0
    assert tracker.counts().jump_rejected == 5
    for _ in range(5):
        tracker.update(frame(t, {"a": [0.2, 0.0, 1.0]}))  # plausibly close: reacquired
        t += DT
    assert tracker.poses()["va"].position_enu_m[0] == pytest.approx(0.2)


def test_rate_warning_below_the_band_and_back() -> None:
    tracker = MocapTracker(config(window_s=0.5))
    warnings = []
    t = 0.0
    for k in range(200):
        slow = 50 <= k < 100
        tracker.update(frame(t, {"a": [0.0, 0.0, 1.0]}))
        warnings += [w for w in tracker.check(t) if w.kind == "rate"]
        t += 2 * DT if slow else DT
    assert [w.active for w in warnings] == [True, False]
    assert warnings[0].value < 80.0 and 80.0 <= warnings[1].value <= 120.0
    assert "band 80..120 Hz" in warnings[0].message


def test_silence_is_a_rate_of_zero() -> None:
    tracker = MocapTracker(config(window_s=0.2))
    feed(tracker, 0.0, 30, lambda t: {"a": [0.0, 0.0, 1.0]})
    tracker.check(0.0)
    warnings = tracker.check(0.6)
    assert ("rate", "stream") in tracker.active_warnings
    assert any(w.kind == "rate" and w.value == 0.0 for w in warnings)


def test_latency_warning_uses_the_median_over_the_window() -> None:
    tracker = MocapTracker(config(window_s=0.2, max_latency_s=0.02))
    t = 0.0
    warnings = []
    for k in range(60):
        latency = 0.05 if k >= 30 else 0.005
        if k == 40:
            latency = 0.0  # one fast frame does not clear a slow stream
        tracker.update(frame(t, {"a": [0.0, 0.0, 1.0]}, latency=latency))
        warnings += [w for w in tracker.check(t) if w.kind == "latency"]
        t += DT
    assert [w.active for w in warnings] == [True]
    assert warnings[0].value > 0.02
    assert tracker.monitor(t).latency_median_s == pytest.approx(0.05)


def test_frame_number_gaps_and_old_frames() -> None:
    tracker = MocapTracker(config())
    for n in (10, 11, 14, 12, 15):
        tracker.update(frame(n * DT, {"a": [0.0, 0.0, 1.0]}, number=n))
    counts = tracker.counts()
    assert counts.frames_received == 4 and counts.frames_missed == 2
    assert counts.frames_out_of_order == 1


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"bodies": {}}, "mocap.bodies"),
        ({"bodies": {"a": "v", "b": "v"}}, "mocap.bodies"),
        ({"expected_rate_hz": -1.0}, "mocap.expected_rate_hz"),
        ({"rate_band_hz": (120.0, 150.0)}, "mocap.rate_band_hz"),
        ({"dropout_timeout_s": 0.001}, "mocap.dropout_timeout_s"),
        ({"reacquire_frames": 0}, "mocap.reacquire_frames"),
        ({"gate_m": math.nan}, "mocap.gate_m"),
    ],
)
def test_config_is_strict(overrides: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        config(**overrides)
    assert info.value.key == key
