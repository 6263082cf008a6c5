"""CSV export of flight logs: one file per channel, flattened columns, right row counts."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from groundstation.cli import main
from groundstation.errors import LogFormatError
from groundstation.export import channel_rows, csv_name, export_csv, flatten
from groundstation.log.mcap_log import read_flight_log
from tests.tui.logs import STATION_IDS, STATION_STEPS, write_sim_log, write_station_log


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as stream:
        reader = csv.DictReader(stream)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


@pytest.fixture(scope="module")
def station_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_station_log(tmp_path_factory.mktemp("export") / "station.mcap")


@pytest.fixture(scope="module")
def station_export(station_log: Path) -> Path:
    export_csv(station_log, station_log.parent / "csv")
    return station_log.parent / "csv"


def test_one_file_per_channel(station_export: Path) -> None:
    assert sorted(p.name for p in station_export.iterdir()) == [
        "control_stats.csv",
        "flock_graph.csv",
        "flock_obstacles.csv",
        "flock_reference.csv",
        "flock_state.csv",
        "station_interlocks.csv",
        "station_mission.csv",
        "station_vehicles.csv",
    ]  # /foxglove/scene left out by default


def test_step_channels_have_named_columns_and_a_row_per_vehicle_and_step(
    station_export: Path, station_log: Path
) -> None:
    n = len(STATION_IDS)
    columns, rows = read_csv(station_export / "flock_state.csv")
    assert columns == ["k", "t", "id", "x", "y", "vx", "vy", "ux", "uy", "fallback"]
    assert len(rows) == STATION_STEPS * n
    log = read_flight_log(station_log)
    last = rows[-1]
    assert int(last["k"]) == STATION_STEPS and int(last["id"]) == n - 1
    assert float(last["x"]) == pytest.approx(log.position_m[-1, -1, 0])
    assert last["fallback"] == "false"

    columns, rows = read_csv(station_export / "control_stats.csv")
    assert columns == [
        "k",
        "t",
        "iterations",
        "residual",
        "converged",
        "compute_ms",
        "solver_ms",
        "fallbacks",
        "infeasible",
        "filtered",
        "kept",
        "relaxed",
        "separation_bound_m",
    ]
    assert len(rows) == STATION_STEPS
    assert [float(r["compute_ms"]) for r in rows].count(150.0) == 1

    columns, rows = read_csv(station_export / "flock_graph.csv")
    assert columns == ["k", "t", "i", "j"] and len(rows) == 2 * STATION_STEPS
    columns, rows = read_csv(station_export / "flock_obstacles.csv")
    assert columns == ["k", "t", "id", "x", "y", "vx", "vy", "radius"]
    assert len(rows) == STATION_STEPS
    columns, rows = read_csv(station_export / "flock_reference.csv")
    assert columns == ["k", "t", "x", "y", "vx", "vy"] and len(rows) == STATION_STEPS


def test_event_channels_are_flattened_generically(station_export: Path) -> None:
    columns, rows = read_csv(station_export / "station_interlocks.csv")
    assert columns == ["t", "vehicle", "kind", "action", "detail"]
    assert len(rows) == 1
    assert float(rows[0]["t"]) == pytest.approx(1.0)
    assert (rows[0]["vehicle"], rows[0]["kind"], rows[0]["action"]) == ("a2", "separation", "HOLD")

    columns, rows = read_csv(station_export / "station_vehicles.csv")
    assert columns[:3] == ["t", "id", "status"]
    assert {"position.0", "position.1", "position.2", "velocity.0", "battery"} <= set(columns)
    assert len(rows) == STATION_STEPS * len(STATION_IDS)  # one row per vehicle and cycle
    held = [r for r in rows if r["id"] == "a2" and r["action"] == "HOLD"]
    assert len(held) == 11 and {r["status"] for r in held} == {"overridden"}

    columns, rows = read_csv(station_export / "station_mission.csv")
    assert columns == ["t", "text"] and [r["text"] for r in rows][-1] == "operator hold a2"


def test_cli_export_of_a_simulator_log_with_the_scene(tmp_path: Path) -> None:
    log = write_sim_log(tmp_path / "sim.mcap", steps=5)
    out = tmp_path / "csv"
    assert main(["export", str(log), "--csv", str(out), "--scene"]) == 0
    names = {p.name for p in out.iterdir()}
    assert "foxglove_scene.csv" in names and "station_interlocks.csv" not in names
    columns, rows = read_csv(out / "flock_state.csv")
    assert len(rows) == 5 * 4 and columns[:5] == ["k", "t", "id", "x", "y"]
    _, scene = read_csv(out / "foxglove_scene.csv")
    assert len(scene) == 5 * 4  # one row per entity (vehicles, links, obstacles, reference)


def test_not_a_log(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n garbage")
    with pytest.raises(LogFormatError, match=r"x\.mcap"):
        export_csv(bad, tmp_path / "out")
    assert main(["export", str(bad), "--csv", str(tmp_path / "out")]) == 2


def test_flattening_rules() -> None:
    assert csv_name("/station/interlocks") == "station_interlocks.csv"
    assert flatten({"a": {"b": [1, None]}, "c": [{"d": 1}]}) == {
        "a.b.0": 1,
        "a.b.1": None,
        "c": '[{"d":1}]',
    }
    rows = channel_rows("/x", {"t": 2.0, "n": 1, "items": [{"n": 5}, {"n": 6}]}, 9.0)
    assert rows == [{"t": 2.0, "n": 1, "items.n": 5}, {"t": 2.0, "n": 1, "items.n": 6}]
    assert channel_rows("/y", {"kind": "estop"}, 3.5) == [{"t": 3.5, "kind": "estop"}]
