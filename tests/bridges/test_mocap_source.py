"""MocapSource end to end: the motioncapture ``mock`` type, and the simulated stream.

Every wait is :meth:`MocapSource.wait_for` (or a polled condition) with a deadline. The
streams run in real time, so the rates and latencies they show depend on how fast the
machine runs them: these tests bound them only where the stream itself sets them (a
latency injected is a floor), and the tracker's arithmetic of rate and latency is tested
exactly, in synthetic time, in test_mocap_tracker.py.
"""

from __future__ import annotations

import math
import queue
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import pytest

from bridges.mocap import (
    MocapConfig,
    MocapError,
    MocapSnapshot,
    MocapSource,
    MocapWarning,
    RigidTransform,
    mock_rigid_bodies,
)
from sim.mocap import BodySample, SimMocapServer, yaw_sample

WINDOW = 0.3


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)  # polling interval of a condition with a deadline


T = TypeVar("T")


def drain(items: queue.SimpleQueue[T]) -> list[T]:
    out = []
    while True:
        try:
            out.append(items.get_nowait())
        except queue.Empty:
            return out


# ---- the motioncapture library's mock --------------------------------------------------


def test_mock_bodies_are_mapped_transformed_and_unknown_ones_ignored() -> None:
    options = {
        "rigid_bodies": mock_rigid_bodies(
            {
                "cf1": ((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0)),
                "cf2": ((-1.0, 0.5, 0.2), (math.cos(0.4), 0.0, math.sin(0.4), 0.0)),
                "wand": ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
            }
        ),
        "frequency": "100",
    }
    cfg = MocapConfig(
        {"cf1": "alpha", "cf2": "beta"}, transform=RigidTransform.y_up(), window_s=WINDOW
    )
    with MocapSource.from_motioncapture("mock", cfg, options=options) as source:
        assert source.wait_for(lambda s: len(s.poses) == 2 and s.rate_hz is not None, 3.0)
        snap = source.snapshot()
        np.testing.assert_allclose(snap.poses["alpha"].position_enu_m, [1.0, -3.0, 2.0], atol=1e-6)
        np.testing.assert_allclose(snap.poses["beta"].position_enu_m, [-1.0, -0.2, 0.5], atol=1e-6)
        # cf2 turned by 0.8 rad about the mocap y axis, which is the world z axis.
        assert snap.poses["beta"].yaw_enu_rad == pytest.approx(0.8, abs=1e-5)
        np.testing.assert_allclose(snap.poses["alpha"].velocity_enu_mps, 0.0, atol=1e-6)
        assert snap.counts.unknown_names == ("wand",) and snap.counts.unknown_bodies > 0
        assert snap.rate_hz is not None and snap.rate_hz > 0.0
        # The body outside the map is ignored: never tracked, never warned about (the
        # stream's own warnings, a rate below its band, depend on the machine's speed).
        assert all(subject != "wand" for _, subject in snap.active_warnings)
        assert not source.dropped_out("alpha")
        assert source.pose("alpha") is not None and source.pose("alpha").source == "mocap"  # type: ignore[union-attr]
        with pytest.raises(KeyError):
            source.pose("wand")


def test_mock_rate_outside_the_band_warns_and_nan_bodies_are_rejected() -> None:
    warnings: queue.SimpleQueue[MocapWarning] = queue.SimpleQueue()
    options = {
        "rigid_bodies": mock_rigid_bodies(
            {
                "cf1": ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0)),
                "cf2": ((math.nan, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0)),
            }
        ),
        "frequency": "50",
    }
    cfg = MocapConfig({"cf1": "a", "cf2": "b"}, expected_rate_hz=100.0, window_s=WINDOW)
    with MocapSource.from_motioncapture(
        "mock", cfg, options=options, on_warning=warnings.put
    ) as source:
        assert source.wait_for(lambda s: ("rate", "stream") in s.active_warnings, 3.0)
        snap = source.snapshot()
        assert snap.counts.nan_rejected > 0 and "b" not in snap.poses
        assert source.dropped_out("b") and not source.dropped_out("a")
        raised = drain(warnings)
        assert any(w.kind == "rate" and w.active and w.value < 80.0 for w in raised)
        assert any(w.kind == "dropout" and w.subject == "b" for w in raised)


def test_unknown_motioncapture_type_and_failed_connect() -> None:
    with pytest.raises(ValueError):
        MocapSource.from_motioncapture("kinect", MocapConfig({"a": "a"}))
    # A type this wheel was built without: the library's RuntimeError is the cause.
    source = MocapSource.from_motioncapture("nokov", MocapConfig({"a": "a"}))
    with pytest.raises(MocapError, match="cannot connect") as info:
        source.start(timeout_s=5.0)
    assert isinstance(info.value.__cause__, RuntimeError)
    assert source.snapshot().error is not None and not source.snapshot().running
    source.close()


# ---- the simulated stream -------------------------------------------------------------


class Scene:
    """Three bodies: cf1 moves at a constant velocity, cf2 and cf3 hover."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()

    def __call__(self) -> Mapping[str, BodySample]:
        t = time.monotonic() - self.t0
        return {
            "cf1": yaw_sample((0.4 * t, -0.2 * t, 1.0), 0.3),
            "cf2": yaw_sample((2.0, 0.0, 1.0), 0.0),
            "cf3": yaw_sample((0.0, 2.0, 1.0), 0.0),
        }


@dataclass
class Stream:
    server: SimMocapServer
    source: MocapSource
    warnings: queue.SimpleQueue[MocapWarning]
    published: queue.SimpleQueue[MocapSnapshot]


@pytest.fixture
def stream() -> Iterator[Stream]:
    # The mocap frame is turned 90° and shifted from the world; the source undoes it.
    rotation = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    translation = np.array([0.5, -1.0, 0.0])
    server = SimMocapServer(
        Scene(),
        rate_hz=100.0,
        mocap_from_world_rotation=rotation,
        mocap_from_world_translation_m=translation,
    )
    server.start()
    world_from_mocap = RigidTransform(rotation, translation).inverse()
    cfg = MocapConfig(
        {"cf1": "v1", "cf2": "v2", "cf3": "v3"},
        transform=world_from_mocap,
        window_s=WINDOW,
        dropout_timeout_s=0.1,
        max_latency_s=0.02,
    )
    warnings: queue.SimpleQueue[MocapWarning] = queue.SimpleQueue()
    published: queue.SimpleQueue[MocapSnapshot] = queue.SimpleQueue()
    source = MocapSource.from_sim_stream(
        server.address, cfg, on_warning=warnings.put, on_publish=published.put
    )
    source.start()
    assert source.wait_for(lambda s: len(s.poses) == 3 and s.rate_hz is not None, 3.0)
    yield Stream(server, source, warnings, published)
    source.close()
    server.stop()


def test_sim_stream_velocity_transform_and_latency(
    stream: Stream,
) -> None:
    source = stream.source
    assert source.wait_for(lambda s: s.counts.bodies_accepted > 150, 3.0)
    snap = source.snapshot()
    v1 = snap.poses["v1"]
    np.testing.assert_allclose(v1.velocity_enu_mps, [0.4, -0.2, 0.0], atol=0.03)
    np.testing.assert_allclose(snap.poses["v2"].position_enu_m, [2.0, 0.0, 1.0], atol=1e-9)
    assert v1.yaw_enu_rad == pytest.approx(0.3, abs=1e-9)
    assert snap.latency_median_s is not None and snap.latency_median_s >= 0.0  # one clock
    assert snap.counts.frames_missed == 0 and snap.counts.reader_malformed == 0
    assert snap.active_warnings == frozenset()


def test_sim_stream_dropout_of_one_body(
    stream: Stream,
) -> None:
    server, source, warnings = stream.server, stream.source, stream.warnings
    server.dropout("cf2", 0.4)
    assert source.wait_for(lambda s: ("dropout", "v2") in s.active_warnings, 2.0)
    assert source.dropped_out("v2") and not source.dropped_out("v1")
    assert source.dropped_out_vehicles() == frozenset({"v2"})
    assert source.fresh_pose("v2") is None and source.fresh_pose("v1") is not None
    assert source.snapshot().bodies["v2"].dropped_out
    assert source.wait_for(lambda s: ("dropout", "v2") not in s.active_warnings, 2.0)
    events = [(w.subject, w.active) for w in drain(warnings) if w.kind == "dropout"]
    # v2's own; a stall of the whole stream on a loaded machine drops out every body for
    # a moment too (a frame-rate warning with it), and each is reacquired.
    assert [e for e in events if e[0] == "v2"] == [("v2", True), ("v2", False)]
    cleared = [e for e in events if not e[1]]
    assert source.snapshot().counts.reacquisitions == len(cleared)


def test_sim_stream_nan_swapped_and_unknown_names_are_never_assigned(
    stream: Stream,
) -> None:
    server, source = stream.server, stream.source
    drain(stream.published)
    start = source.snapshot().counts

    server.nan_frames("cf3", 2)
    assert source.wait_for(lambda s: s.counts.nan_rejected == start.nan_rejected + 2, 2.0)
    server.swap_names("cf2", "cf3", 3)
    assert source.wait_for(lambda s: s.counts.jump_rejected == start.jump_rejected + 6, 2.0)
    server.rename("cf1", "cf9", 2)
    assert source.wait_for(lambda s: s.counts.unknown_bodies == start.unknown_bodies + 2, 2.0)
    seen = drain(stream.published)  # every snapshot made since the faults began
    assert len(seen) > 5
    # Nobody ever took another body's place: cf2 and cf3 stayed put in every snapshot.
    for snap in seen:
        np.testing.assert_allclose(snap.poses["v2"].position_enu_m, [2.0, 0.0, 1.0], atol=1e-9)
        np.testing.assert_allclose(snap.poses["v3"].position_enu_m, [0.0, 2.0, 1.0], atol=1e-9)
    assert source.snapshot().counts.unknown_names == ("cf9",)
    last = seen[-1].poses["v1"].time_s
    assert source.wait_for(lambda s: s.poses["v1"].time_s > last, 1.0)  # cf1 still tracked
    assert not source.dropped_out("v1") and source.snapshot().active_warnings == frozenset()


def test_sim_stream_latency_and_rate_warnings(
    stream: Stream,
) -> None:
    server, source, warnings = stream.server, stream.source, stream.warnings
    server.set_latency(0.05)
    assert source.wait_for(lambda s: ("latency", "stream") in s.active_warnings, 2.0)
    # The window median reaches the new latency once the window holds only delayed frames.
    assert source.wait_for(
        lambda s: s.latency_median_s is not None and s.latency_median_s >= 0.045, 3.0
    )
    latency = source.snapshot().latency_median_s
    assert latency is not None and latency >= 0.045  # the injected 0.05 s, at least
    server.set_latency(0.0)
    server.set_rate(50.0)
    assert source.wait_for(lambda s: ("rate", "stream") in s.active_warnings, 2.0)
    assert source.wait_for(lambda s: ("latency", "stream") not in s.active_warnings, 2.0)
    server.set_rate(100.0)
    assert source.wait_for(lambda s: ("rate", "stream") not in s.active_warnings, 2.0)
    kinds = [(w.kind, w.active) for w in drain(warnings) if w.kind in ("rate", "latency")]
    assert kinds.count(("latency", True)) == 1
    # The rate warning may also flap while the latency changes on a loaded machine; each
    # warning raised is cleared again, in turn, and none is left active.
    for kind in ("latency", "rate"):
        states = [active for k, active in kinds if k == kind]
        assert states and states == [True, False] * (len(states) // 2)
    server.pause()
    assert source.wait_for(lambda s: len(s.active_warnings) >= 4, 2.0)  # silent: rate 0, all out
    assert source.dropped_out_vehicles() == frozenset({"v1", "v2", "v3"})


def test_sim_stream_without_a_shared_clock_reports_server_latency_only() -> None:
    server = SimMocapServer(lambda: {"cf1": BodySample((0.0, 0.0, 1.0))}, rate_hz=100.0)
    server.start()
    server.set_latency(0.03)
    try:
        # A clock 1000 s off the server's: only the server-side latency can be known.
        def clock() -> float:
            return time.monotonic() + 1000.0

        cfg = MocapConfig({"cf1": "v1"}, window_s=WINDOW, max_latency_s=0.1)
        opened_s = clock()
        with MocapSource.from_sim_stream(
            server.address, cfg, clock=clock, shared_clock=False
        ) as source:
            assert source.wait_for(
                lambda s: s.latency_median_s is not None and "v1" in s.poses, 3.0
            )
            latency = source.snapshot().latency_median_s
            assert latency is not None and latency >= 0.028  # the server's 0.03 s
            pose = source.snapshot().poses["v1"]
            assert opened_s <= pose.time_s <= clock()  # on the station's clock
    finally:
        server.stop()
