"""Flight logs: MCAP round trip, schemas, Foxglove scene and failure modes."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import Writer

from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.types import ControlStats, Obstacle, Reference, StepRecord
from groundstation.errors import LogFormatError
from groundstation.log import mcap_log
from groundstation.log.mcap_log import (
    FlightLogWriter,
    flight_log_from_records,
    read_flight_log,
    run_metadata,
)

START_NS = 1_700_000_000_123_456_789
STEP_TOPICS = ("/flock/state", "/flock/reference", "/flock/obstacles", "/flock/graph")
ALL_TOPICS = (*STEP_TOPICS, "/control/stats", "/foxglove/scene")


def synthetic_records(n: int = 3, dim: int = 2, steps: int = 20, seed: int = 0) -> list[StepRecord]:
    """Random but well-formed steps: two obstacles (one moving), changing edges and stats."""
    rng = np.random.default_rng(seed)
    records = []
    for k in range(steps):
        t_s = 0.1 * k
        position = rng.normal(scale=4.0, size=(n, dim))
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
        edges = tuple(pair for pair in pairs if rng.random() < 0.6)
        records.append(
            StepRecord(
                k=k,
                t_s=t_s,
                position_m=position,
                velocity_mps=rng.normal(size=(n, dim)),
                input_mps2=rng.uniform(-2.0, 2.0, size=(n, dim)),
                reference=Reference(np.full(dim, t_s), np.ones(dim)),
                obstacles=(
                    Obstacle(np.full(dim, 40.0), np.zeros(dim), 5.0),
                    Obstacle(np.full(dim, 4.5) - 0.1 * t_s, np.full(dim, -0.1), 0.25),
                ),
                edges=edges,
                stats=ControlStats(
                    iterations=int(rng.integers(1, 11)),
                    residual=float(rng.uniform(0.0, 0.5)),
                    converged=bool(rng.random() < 0.7),
                    compute_ms=float(rng.uniform(1.0, 50.0)),
                    solver_ms=float(rng.uniform(0.5, 30.0)),
                    fallbacks=int(rng.integers(0, n + 1)),
                    infeasible=int(rng.integers(0, 3)),
                ),
                fallback_mask=rng.random(n) < 0.3,
            )
        )
    return records


def metadata(n: int = 3, dim: int = 2) -> dict[str, str]:
    return run_metadata(
        scenario="unit-test",
        controller="dmpc",
        flock=FlockParams(dim=dim),
        admm=AdmmParams(),
        n=n,
    )


def write_log(path: Path, records: list[StepRecord], dim: int = 2) -> None:
    n = records[0].position_m.shape[0]
    with FlightLogWriter(path, metadata=metadata(n, dim), start_time_ns=START_NS) as writer:
        for record in records:
            writer.write_step(record)


def messages_by_topic(path: Path) -> dict[str, list[tuple[Any, Any, Any]]]:
    out: dict[str, list[tuple[Any, Any, Any]]] = defaultdict(list)
    with open(path, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            out[channel.topic].append((schema, channel, message))
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_round_trip_gives_back_the_records(tmp_path: Path, dim: int) -> None:
    records = synthetic_records(n=3, dim=dim)
    path = tmp_path / "run.mcap"
    write_log(path, records, dim)

    log = read_flight_log(path)

    assert (log.n_steps, log.n, log.dim, log.n_obstacles) == (20, 3, dim, 2)
    np.testing.assert_array_equal(log.k, np.arange(20))
    np.testing.assert_array_equal(log.t_s, [r.t_s for r in records])
    np.testing.assert_array_equal(log.position_m, [r.position_m for r in records])
    np.testing.assert_array_equal(log.velocity_mps, [r.velocity_mps for r in records])
    np.testing.assert_array_equal(log.input_mps2, [r.input_mps2 for r in records])
    np.testing.assert_array_equal(log.fallback_mask, [r.fallback_mask for r in records])
    np.testing.assert_array_equal(
        log.reference_position_m, [r.reference.position_m for r in records]
    )
    np.testing.assert_array_equal(
        log.reference_velocity_mps, [r.reference.velocity_mps for r in records]
    )
    np.testing.assert_array_equal(
        log.obstacle_position_m, [[o.position_m for o in r.obstacles] for r in records]
    )
    np.testing.assert_array_equal(
        log.obstacle_velocity_mps, [[o.velocity_mps for o in r.obstacles] for r in records]
    )
    np.testing.assert_array_equal(log.obstacle_radius_m, [5.0, 0.25])
    assert log.edges == tuple(r.edges for r in records)
    for field in ("iterations", "residual", "converged", "compute_ms", "solver_ms"):
        np.testing.assert_array_equal(
            getattr(log, field), [getattr(r.stats, field) for r in records]
        )
    np.testing.assert_array_equal(log.fallbacks, [r.stats.fallbacks for r in records])
    np.testing.assert_array_equal(log.infeasible, [r.stats.infeasible for r in records])
    # The in-memory path gives the same arrays as the file.
    direct = flight_log_from_records(records, log.metadata)
    np.testing.assert_array_equal(direct.position_m, log.position_m)
    np.testing.assert_array_equal(direct.obstacle_position_m, log.obstacle_position_m)


def test_read_back_is_frozen_and_read_only(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_log(path, synthetic_records())
    log = read_flight_log(path)
    with pytest.raises(ValueError, match="read-only"):
        log.position_m[0, 0, 0] = 1.0
    with pytest.raises(TypeError):
        log.metadata["scenario"] = "other"  # type: ignore[index]
    with pytest.raises(AttributeError):
        log.t_s = np.zeros(1)  # type: ignore[misc]


def test_run_metadata_is_stored(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_log(path, synthetic_records())
    log = read_flight_log(path)
    for key, value in metadata().items():
        assert log.metadata[key] == value
    assert json.loads(log.metadata["flock_params"])["r_comm_m"] == 7.0
    assert json.loads(log.metadata["admm_params"])["max_iterations"] == 10
    assert log.metadata["log.start_time_ns"] == str(START_NS)
    assert log.metadata["log.format_version"] == mcap_log.FORMAT_VERSION
    assert log.metadata_float("r_sep_m") == 5.0
    assert log.metadata_float("scenario") is None
    assert log.metadata_float("absent") is None


@pytest.mark.parametrize("dim", [2, 3])
def test_every_message_validates_against_its_registered_schema(tmp_path: Path, dim: int) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    path = tmp_path / "run.mcap"
    with FlightLogWriter(path, metadata=metadata(3, dim), start_time_ns=START_NS) as writer:
        for record in synthetic_records(n=3, dim=dim):
            writer.write_step(record)
        writer.write_event("/safety/events", {"kind": "hold", "vehicle": 1}, 0.35)

    by_topic = messages_by_topic(path)

    assert set(by_topic) == {*ALL_TOPICS, "/safety/events"}
    for topic in ALL_TOPICS:
        assert len(by_topic[topic]) == 20, topic
    validators: dict[int, Any] = {}
    checked = 0
    for entries in by_topic.values():
        for schema, channel, message in entries:
            assert schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            if schema.id not in validators:
                schema_json = json.loads(schema.data)
                validator_class = jsonschema.validators.validator_for(schema_json)
                validator_class.check_schema(schema_json)
                validators[schema.id] = validator_class(schema_json)
            validators[schema.id].validate(json.loads(message.data))
            checked += 1
    assert checked == 6 * 20 + 1


def test_schemas_reject_a_malformed_message() -> None:
    jsonschema = pytest.importorskip("jsonschema")
    bad_state = {"k": 0, "t": 0.0, "vehicles": [{"id": 0, "position": [0.0, 0.0]}]}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad_state, mcap_log.STATE_SCHEMA)
    bad_scene = {"deletions": [], "entities": [{"id": "vehicles", "frame_id": "world"}]}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad_scene, mcap_log.SCENE_SCHEMA)


@pytest.mark.parametrize("dim", [2, 3])
def test_scene_is_a_foxglove_scene_update_of_the_flock(tmp_path: Path, dim: int) -> None:
    records = synthetic_records(n=3, dim=dim)
    path = tmp_path / "run.mcap"
    write_log(path, records, dim)

    scene = messages_by_topic(path)["/foxglove/scene"]

    r_sep = FlockParams().r_sep_m
    for (schema, _channel, message), record in zip(scene, records, strict=True):
        assert schema.name == "foxglove.SceneUpdate"
        update = json.loads(message.data)
        entities = {entity["id"]: entity for entity in update["entities"]}
        assert set(entities) == {"vehicles", "proximity_links", "obstacles", "reference"}
        stamp_ns = START_NS + round(record.t_s * 1e9)
        for entity in entities.values():
            assert entity["frame_id"] == "world"
            assert entity["timestamp"] == {
                "sec": stamp_ns // 1_000_000_000,
                "nsec": stamp_ns % 1_000_000_000,
            }
        vehicles = entities["vehicles"]
        for i, sphere in enumerate(vehicles["spheres"]):
            center = sphere["pose"]["position"]
            expected = [*record.position_m[i], 0.0][:3]
            assert [center["x"], center["y"], center["z"]] == expected
            # Radius r_sep/2: two spheres touch exactly at the separation bound (6).
            assert sphere["size"] == {"x": r_sep, "y": r_sep, "z": r_sep}
        assert [text["text"] for text in vehicles["texts"]] == ["v0", "v1", "v2"]
        (links,) = entities["proximity_links"]["lines"]
        assert links["type"] == 2  # LINE_LIST
        assert len(links["points"]) == 2 * len(record.edges)
        diameters = [s["size"]["x"] for s in entities["obstacles"]["spheres"]]
        assert diameters == [2.0 * o.radius_m for o in record.obstacles]
        assert len(entities["reference"]["spheres"]) == 1


def test_message_times_are_start_plus_run_time(tmp_path: Path) -> None:
    records = synthetic_records()
    path = tmp_path / "run.mcap"
    write_log(path, records)

    with open(path, "rb") as stream:
        reader = make_reader(stream)
        header = reader.get_header()
        assert (header.profile, header.library) == ("", "groundstation")
        times: dict[str, list[int]] = defaultdict(list)
        for _schema, channel, message in reader.iter_messages():
            assert message.publish_time == message.log_time
            times[channel.topic].append(message.log_time)

    expected = [START_NS + round(r.t_s * 1e9) for r in records]
    for topic in ALL_TOPICS:
        assert times[topic] == expected


def test_exception_inside_with_still_leaves_a_readable_file(tmp_path: Path) -> None:
    path = tmp_path / "crashed.mcap"
    records = synthetic_records()
    with (
        pytest.raises(RuntimeError, match="controller blew up"),
        FlightLogWriter(path, metadata=metadata()) as writer,
    ):
        for record in records[:7]:
            writer.write_step(record)
        raise RuntimeError("controller blew up")

    log = read_flight_log(path)
    assert log.n_steps == 7
    np.testing.assert_array_equal(log.position_m, [r.position_m for r in records[:7]])


def test_non_finite_values_are_null_in_json_and_nan_when_read(tmp_path: Path) -> None:
    records = synthetic_records()
    bad = records[4]
    position = bad.position_m.copy()
    position[1] = [math.nan, math.inf]
    records[4] = StepRecord(
        k=bad.k,
        t_s=bad.t_s,
        position_m=position,
        velocity_mps=bad.velocity_mps,
        input_mps2=bad.input_mps2,
        reference=bad.reference,
        obstacles=bad.obstacles,
        edges=((0, 1), (0, 2)),
        stats=ControlStats(residual=math.inf),
        fallback_mask=bad.fallback_mask,
    )
    path = tmp_path / "run.mcap"
    write_log(path, records)

    log = read_flight_log(path)
    assert np.all(np.isnan(log.position_m[4, 1]))
    assert math.isnan(log.residual[4])
    np.testing.assert_array_equal(log.position_m[4, [0, 2]], position[[0, 2]])
    update = json.loads(messages_by_topic(path)["/foxglove/scene"][4][2].data)
    entities = {entity["id"]: entity for entity in update["entities"]}
    assert len(entities["vehicles"]["spheres"]) == 2  # the vehicle without a pose is left out
    assert len(entities["proximity_links"]["lines"][0]["points"]) == 2  # and its link


def test_events_are_written_on_their_own_channel(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with FlightLogWriter(path, metadata=metadata(), start_time_ns=START_NS) as writer:
        writer.write_event("/safety/events", {"kind": "brake", "vehicle": 2}, 1.5)
        writer.write_event("/safety/events", {"kind": "land", "vehicle": 2}, 2.0)
        writer.write_event("/mission/mode", {"mode": "GUIDED"}, 0.5)
        for record in synthetic_records():
            writer.write_step(record)

    by_topic = messages_by_topic(path)
    events = [json.loads(m.data) for _s, _c, m in by_topic["/safety/events"]]
    assert events == [{"kind": "brake", "vehicle": 2}, {"kind": "land", "vehicle": 2}]
    schema, _channel, message = by_topic["/mission/mode"][0]
    assert (schema.name, json.loads(schema.data)) == ("groundstation.Event", {"type": "object"})
    assert message.log_time == START_NS + 500_000_000
    assert read_flight_log(path).n_steps == 20


def test_non_mcap_file_raises_log_format_error_naming_the_path(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("this is not an MCAP file\n")
    with pytest.raises(LogFormatError, match=str(path)) as caught:
        read_flight_log(path)
    assert isinstance(caught.value.__cause__, McapError)

    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogFormatError, match=str(empty)):
        read_flight_log(empty)


def test_a_truncated_file_is_read_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    records = synthetic_records()
    md = metadata(records[0].position_m.shape[0], 2)
    with FlightLogWriter(path, metadata=md, start_time_ns=START_NS, chunk_size=2048) as log:
        for r in records:
            log.write_step(r)
    full = read_flight_log(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    half = read_flight_log(path)
    assert 1 <= half.k.size < full.k.size
    np.testing.assert_array_equal(half.position_m, full.position_m[: half.k.size])


def test_a_file_cut_before_its_first_chunk_raises_log_format_error(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_log(path, synthetic_records())
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(LogFormatError, match=str(path)):
        read_flight_log(path)


def test_mcap_without_flock_state_raises_log_format_error(tmp_path: Path) -> None:
    path = tmp_path / "other.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema_id = writer.register_schema("other", "jsonschema", b'{"type":"object"}')
        channel_id = writer.register_channel("/other", "json", schema_id)
        writer.add_message(channel_id, log_time=1, publish_time=1, data=b"{}")
        writer.finish()
    with pytest.raises(LogFormatError, match=r"/flock/state") as caught:
        read_flight_log(path)
    assert str(path) in str(caught.value)


def test_missing_required_metadata_is_refused_before_creating_the_file(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    incomplete = metadata()
    del incomplete["r_comm_m"]
    with pytest.raises(LogFormatError, match="r_comm_m"):
        FlightLogWriter(path, metadata=incomplete)
    with pytest.raises(LogFormatError, match="r_sep_m"):
        FlightLogWriter(path, metadata={**metadata(), "r_sep_m": "-1"})
    for reserved in ("log.start_time_ns", "log.anything"):
        with pytest.raises(LogFormatError, match="reserved"):
            FlightLogWriter(path, metadata={**metadata(), reserved: "0"})
    assert not path.exists()


def test_steps_that_do_not_fit_the_log_are_refused(tmp_path: Path) -> None:
    records = synthetic_records()
    with FlightLogWriter(tmp_path / "run.mcap", metadata=metadata()) as writer:
        writer.write_step(records[1])
        with pytest.raises(LogFormatError, match="does not follow"):
            writer.write_step(records[0])
        with pytest.raises(LogFormatError, match="n=4"):
            writer.write_step(synthetic_records(n=4)[2])
        for bad_edge in [(1, 0), (0, 3), (2, 2)]:
            with pytest.raises(LogFormatError, match="edge"):
                writer.write_step(replace(records[2], edges=(bad_edge,)))
        with pytest.raises(LogFormatError, match="not a free event topic"):
            writer.write_event("/flock/state", {}, 0.0)
        with pytest.raises(LogFormatError, match="not JSON"):
            writer.write_event("/safety/events", {"when": object()}, 0.0)
        writer.write_step(records[2])
    with pytest.raises(LogFormatError, match="closed"):
        writer.write_step(records[3])
    assert read_flight_log(tmp_path / "run.mcap").n_steps == 2


def test_mcap_errors_are_translated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_args: object, **_kwargs: object) -> None:
        raise McapError("disk says no")

    with FlightLogWriter(tmp_path / "run.mcap", metadata=metadata()) as writer:
        monkeypatch.setattr(Writer, "add_message", refuse)
        with pytest.raises(LogFormatError, match="disk says no") as caught:
            writer.write_step(synthetic_records()[0])
        assert isinstance(caught.value.__cause__, McapError)
        monkeypatch.undo()


def test_a_log_whose_writer_died_is_read_up_to_its_last_flush(tmp_path: Path) -> None:
    """A station killed mid-flight (no summary, no footer) loses at most what it had
    not flushed: LogSink flushes each second, read_flight_log reads the complete chunks."""
    import os
    import subprocess
    import sys
    import textwrap

    path = tmp_path / "crashed.mcap"
    code = textwrap.dedent(
        f"""
        import os, time
        from groundstation.control.factory import make_controller
        from groundstation.errors import LogFormatError
        from groundstation.log.mcap_log import read_flight_log, run_metadata
        from groundstation.runtime.logsink import LogSink
        from sim.runner import run_scenario
        from sim.scenario import load_builtin
        sc = load_builtin("paper")
        ctl = make_controller("olfati-saber", sc.flock, sc.admm, sc.initial_state.n)
        md = run_metadata(scenario=sc.name, controller=ctl.name, flock=sc.flock,
                          n=sc.initial_state.n)
        sink = LogSink({str(path)!r}, md, flush_interval_s=0.2)
        run_scenario(sc, ctl, steps=40, on_step=sink.step)

        def on_disk():
            try:
                return read_flight_log({str(path)!r}).k.size
            except LogFormatError:  # no complete chunk yet
                return 0

        # Until the sink, never closed, has flushed every step by itself (bounded).
        deadline = time.monotonic() + 60
        while on_disk() < 40 and time.monotonic() < deadline:
            time.sleep(0.05)  # polling the file with a deadline
        os._exit(9)  # die without finishing the file
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], timeout=120, env=os.environ.copy())
    assert proc.returncode == 9
    with pytest.raises(Exception):  # noqa: B017 - the seeking reader has no summary
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            list(make_reader(f).iter_messages())
    log = read_flight_log(path)
    assert log.k.size == 40
    assert log.metadata["controller"] == "olfati-saber"
