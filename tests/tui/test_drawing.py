"""The character drawings: map geometry and the plots' threshold line (pure, no app)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.types import Obstacle, frozen_array
from groundstation.runtime.snapshot import StationSnapshot, VehicleSnapshot
from groundstation.tui import mapview
from groundstation.tui.mapview import ROW_ASPECT, find_label, nice_scale, render_map
from groundstation.tui.plot import LOW_POINT, POINT, THRESHOLD, render_series


def vehicle(vid: str, x: float, y: float) -> VehicleSnapshot:
    return VehicleSnapshot(
        vehicle_id=vid,
        status="flocking",
        action="NONE",
        mode="GUIDED",
        armed=True,
        landed=False,
        link_ok=True,
        battery_fraction=None,
        pose_age_s=0.0,
        position_enu_m=frozen_array([x, y, 2.0]),
        velocity_enu_mps=frozen_array([0.0, 0.0, 0.0]),
        setpoint_velocity_enu_mps=None,
    )


def snapshot(**overrides: object) -> StationSnapshot:
    fields: dict[str, object] = dict(
        t_s=0.0,
        mission="m",
        phase="flock",
        vehicles=(vehicle("v1", 0.0, 0.0), vehicle("v2", 10.0, 0.0), vehicle("v3", 0.0, 6.0)),
        reference_position_m=frozen_array([5.0, 3.0]),
        reference_velocity_mps=frozen_array([1.0, 0.0]),
        obstacles=(Obstacle(np.array([20.0, 4.0]), np.zeros(2), 3.0),),
        edges=((0, 1),),
        fence_polygon_m=frozen_array([[-5.0, -5.0], [30.0, -5.0], [30.0, 12.0], [-5.0, 12.0]]),
        r_sep_m=1.5,
        r_comm_m=12.0,
        min_separation_m=6.0,
        tracking_error_m=1.0,
        iterations=3,
        residual=0.01,
        compute_ms=10.0,
        period_ms=100.0,
        fallbacks=0,
        missed_deadlines=0,
        events=(),
    )
    fields.update(overrides)
    return StationSnapshot(**fields)  # type: ignore[arg-type]


def test_everything_is_drawn_where_it_is() -> None:
    snap = snapshot()
    grid = render_map(snap, 72, 20, selected=2)
    assert len(grid.lines) == 20 and {len(line) for line in grid.lines} == {72}
    for v in snap.vehicles[:2]:
        assert v.position_enu_m is not None
        col, row = grid.cell_of(*v.position_enu_m[:2])
        assert grid.lines[row][col : col + 2] == v.vehicle_id
    col, row = grid.cell_of(0.0, 6.0)
    assert grid.lines[row][col - 1 : col + 3] == "[v3]"
    col, row = grid.cell_of(5.0, 3.0)
    assert grid.lines[row][col] == "*"
    # The link v1-v2 is a row of dots between them.
    c1, r1 = grid.cell_of(0.0, 0.0)
    c2, _ = grid.cell_of(10.0, 0.0)
    assert set(grid.lines[r1][c1 + 2 : c2]) == {"."}
    # The fence's corners and edges.
    for corner in ((-5.0, -5.0), (30.0, 12.0)):
        c, r = grid.cell_of(*corner)
        assert grid.lines[r][c] == "#"


def test_an_obstacle_is_a_ring_of_its_radius() -> None:
    grid = render_map(snapshot(), 72, 20)
    centre = grid.cell_of(20.0, 4.0)
    assert grid.lines[centre[1]][centre[0]] == "+"
    ring = [
        (col, row)
        for row, (line, kinds) in enumerate(zip(grid.lines, grid.kinds, strict=True))
        for col, (char, kind) in enumerate(zip(line, kinds, strict=True))
        if char == "o" and kind == mapview.OBSTACLE
    ]
    assert len(ring) >= 8
    s = grid.metres_per_column
    for col, row in ring:
        dx = (col - centre[0]) * s
        dy = (row - centre[1]) * s * ROW_ASPECT
        # Within a cell's rounding of r_o = 3 m.
        assert math.hypot(dx, dy) == pytest.approx(3.0, abs=1.5 * s * ROW_ASPECT)


def test_labels_that_would_collide_are_nudged_not_lost() -> None:
    crowd = tuple(vehicle(f"v{i}", 0.1 * i, 0.0) for i in range(1, 4))
    grid = render_map(snapshot(vehicles=crowd, edges=()), 40, 12, selected=0)
    assert find_label(grid, "[v1]")
    assert find_label(grid, "v2") and find_label(grid, "v3")


def test_scale_ladder_and_bounds() -> None:
    assert [nice_scale(x) for x in (0.09, 0.11, 0.3, 0.7, 1.0, 2.2, 40.0)] == [
        0.1,
        0.2,
        0.5,
        1.0,
        1.0,
        2.5,
        50.0,
    ]
    x0, x1, y0, y1 = mapview.world_bounds(snapshot())
    assert (x0, x1, y0, y1) == (-5.0, 30.0, -5.0, 12.0)  # the fence encloses everything
    fx0, fx1, _, _ = mapview.flock_bounds(snapshot())
    assert (fx0, fx1) == (-6.0, 16.0)  # vehicles and reference, ± r_c / 2


def test_a_map_without_positions_still_renders() -> None:
    lost = VehicleSnapshot(
        "v1", "idle", "NONE", "", False, True, False, None, None, None, None, None
    )
    grid = render_map(
        snapshot(
            vehicles=(lost,),
            edges=(),
            obstacles=(),
            fence_polygon_m=None,
            reference_position_m=frozen_array([math.nan, math.nan]),
        ),
        30,
        8,
    )
    assert grid.text.strip() == ""


def test_series_plot_draws_the_threshold_and_marks_samples_below_it() -> None:
    values = [6.0, 5.0, 4.0, 1.0, math.nan, 3.0]
    plot = render_series(values, 20, 8, threshold=2.0, floor_zero=True)
    assert plot.threshold_row is not None
    body = [line[6:] for line in plot.lines]
    assert body[plot.threshold_row].count(THRESHOLD) >= 10
    assert "2|" in plot.lines[plot.threshold_row][:6]
    assert sum(line.count(POINT) for line in body) == 4  # 6, 5, 4, 3 (NaN leaves a gap)
    assert sum(line.count(LOW_POINT) for line in body) == 1  # 1 < r_n
    low_row = next(r for r, line in enumerate(body) if LOW_POINT in line)
    assert low_row > plot.threshold_row  # below the line on screen
    assert plot.y_min == 0.0 and plot.y_max >= 6.0


def test_the_controller_figures_show_what_holds_by_construction_and_the_gap() -> None:
    import dataclasses

    from groundstation.control.guarantee import guarantees
    from groundstation.tui.widgets import stats_lines
    from sim.scenario import load_builtin
    from tests.tui.fakes import FakeStation

    station = FakeStation()
    base = station.snapshot()
    assert base is not None
    plain = stats_lines(base)
    assert not any("construction" in line for line in plain)  # nothing promised, none shown
    paper = load_builtin("paper")
    snapshot = dataclasses.replace(
        base,
        separation_bound_m=1.5004,
        filter_changed=3,
        filter_kept=1,
        cost_gap=0.034,
        guarantees=tuple(guarantees(paper.flock, paper.admm).lines()),
    )
    lines = stats_lines(snapshot)
    assert all(len(line) <= 30 for line in lines)
    assert "held >= 1.50 m by construction" in lines
    assert "filter chg 3 kept 1" in lines
    assert "gap to central +3.4 %" in lines
    assert any(line.startswith("Lemma 1 fails") for line in lines)
    assert any(line.startswith("Assump. 2 fails") for line in lines)
