"""``groundstation tui`` and ``export`` on the command line, and what they compose."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from groundstation.cli import build_parser, main
from groundstation.errors import GroundStationError
from groundstation.tui import launch
from groundstation.tui.app import DashboardApp
from groundstation.tui.replay import ReplaySource
from tests.tui.fakes import FakeStation
from tests.tui.logs import write_station_log

ROOT = Path(__file__).resolve().parents[2]


def test_the_parser_knows_tui_and_export() -> None:
    args = build_parser().parse_args(["tui", "--replay", "run.mcap", "--paused"])
    assert (args.replay, args.paused, args.mission) == (Path("run.mcap"), True, None)
    args = build_parser().parse_args(["tui", "examples/sitl-4.toml", "--sitl"])
    assert (args.mission, args.sitl, args.replay) == ("examples/sitl-4.toml", "sim", None)
    args = build_parser().parse_args(["tui", "examples/ardupilot-3.toml", "--sitl", "ardupilot"])
    assert args.sitl == "ardupilot"
    args = build_parser().parse_args(["export", "run.mcap", "--csv", "out"])
    assert (args.log, args.csv, args.scene) == (Path("run.mcap"), Path("out"), False)


def test_the_fake_and_the_station_offer_every_operator_method() -> None:
    from groundstation.runtime.station import Station

    assert launch.missing_operator_methods(FakeStation()) == []
    assert launch.missing_operator_methods(Station) == []
    assert launch.missing_operator_methods(object()) == list(launch.OPERATOR_METHODS)


def test_live_mode_refuses_a_station_without_operator_controls(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import groundstation.runtime.station as station_module

    class OldStation:
        def fly(self) -> None: ...

    monkeypatch.setattr(station_module, "Station", OldStation)
    with pytest.raises(GroundStationError, match="no operator interface"):
        launch.run_live("sitl-4")
    assert main(["tui", "sitl-4"]) == 2  # reported, nothing started


def test_replay_draws_the_fence_of_the_mission_in_the_log(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    shown: list[DashboardApp] = []
    monkeypatch.setattr(DashboardApp, "run", lambda self, **kw: shown.append(self))
    mission = ROOT / "examples" / "sitl-4.toml"
    log = write_station_log(tmp_path / "flight.mcap", mission_source=str(mission))
    assert main(["tui", "--replay", str(log)]) == 0
    (app,) = shown
    assert isinstance(app.source, ReplaySource)
    fence = app.source.snapshot_at(0.5).fence_polygon_m
    assert fence is not None
    np.testing.assert_allclose(fence.min(axis=0), [-8.0, -8.0])  # sitl-4's geofence box
    # A mission that cannot be found any more: replayed without a fence.
    log = write_station_log(tmp_path / "moved.mcap", mission_source=str(tmp_path / "gone.toml"))
    launch.run_replay(log)
    assert shown[-1].source.snapshot_at(0.5).fence_polygon_m is None  # type: ignore[union-attr]
