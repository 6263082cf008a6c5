"""The dashboard's widgets. Each shows what the app sets on its attributes.

"Attributes down, messages up": the app assigns a snapshot (and the selected vehicle)
to each widget; widgets never reach into the station or the log.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import ClassVar, Final

import numpy as np
from rich.text import Text
from textual.app import RenderResult
from textual.reactive import reactive
from textual.widget import Widget
from textual.widgets import DataTable, Static

from groundstation.runtime.snapshot import StationSnapshot, VehicleSnapshot
from groundstation.tui import mapview
from groundstation.tui.plot import render_series

_KIND_STYLES: Final = {
    mapview.VEHICLE: "bold",
    mapview.SELECTED: "bold reverse",
    mapview.OBSTACLE: "blue",
    mapview.REFERENCE: "bold cyan",
    mapview.LINK: "dim",
    mapview.FENCE: "yellow",
}


def _speed(values: object) -> float | None:
    if values is None:
        return None
    arr = np.asarray(values, dtype=np.float64).reshape(-1)[:2]
    if arr.size < 2 or not np.all(np.isfinite(arr)):
        return None
    return float(np.hypot(arr[0], arr[1]))


def _num(value: float | None, fmt: str = "{:.2f}") -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return fmt.format(value)


TABLE_COLUMNS: Final = (
    ("sel", " "),
    ("id", "id"),
    ("link", "link"),
    ("mode", "mode"),
    ("armed", "arm"),
    ("battery", "bat"),
    ("age", "age s"),
    ("speed", "v m/s"),
    ("setpoint", "sp m/s"),
    ("status", "status"),
    ("interlock", "intlk"),
)
"""(column key, header) of the vehicle table."""

_COLUMN_WIDTHS: Final = {
    "sel": 1,
    "link": 4,
    "mode": 9,
    "armed": 3,
    "battery": 4,
    "age": 5,
    "speed": 5,
    "setpoint": 6,
    "status": 10,
    "interlock": 5,
}


def vehicle_row(vehicle: VehicleSnapshot, selected: bool) -> tuple[str, ...]:
    """One table row, as plain text in the order of :data:`TABLE_COLUMNS`."""
    battery = vehicle.battery_fraction
    return (
        ">" if selected else " ",
        vehicle.vehicle_id,
        "ok" if vehicle.link_ok else "LOST",
        vehicle.mode or "-",
        "yes" if vehicle.armed else "no",
        "-" if battery is None else f"{100 * battery:.0f}%",
        _num(vehicle.pose_age_s),
        _num(_speed(vehicle.velocity_enu_mps)),
        _num(_speed(vehicle.setpoint_velocity_enu_mps)),
        vehicle.status,
        "-" if vehicle.action == "NONE" else vehicle.action,
    )


def stats_lines(snapshot: StationSnapshot) -> list[str]:
    """The controller and flock figures, one short line each (<= 30 characters)."""
    period = snapshot.period_ms
    load = snapshot.compute_ms / period if period > 0 and math.isfinite(snapshot.compute_ms) else 0
    filled = min(max(round(8 * load), 0), 8)
    gauge = "#" * filled + "." * (8 - filled) + ("!" if load > 1.0 else "")
    sep = snapshot.min_separation_m
    sep_text = "-" if not math.isfinite(sep) else f"{sep:.2f}"
    warn = " LOW" if math.isfinite(sep) and sep < snapshot.r_sep_m else ""
    bound = snapshot.separation_bound_m
    lines = [
        f"ADMM it {snapshot.iterations:>3}  res {_num(snapshot.residual, '{:.3g}')}",
        f"step {_num(snapshot.compute_ms, '{:.0f}')}/{period:.0f} ms [{gauge}]",
        f"fallbacks {snapshot.fallbacks}  missed {snapshot.missed_deadlines}",
        f"min sep {sep_text} m (r_n {snapshot.r_sep_m:g}){warn}",
        f"track e {_num(snapshot.tracking_error_m)}",
    ]
    if math.isfinite(bound):
        lines.append(f"held >= {bound:.2f} m by construction"[:30])
        lines.append(f"filter chg {snapshot.filter_changed} kept {snapshot.filter_kept}"[:30])
    if math.isfinite(snapshot.cost_gap):
        lines.append(f"gap to central {100.0 * snapshot.cost_gap:+.1f} %"[:30])
    return lines + list(snapshot.guarantees)


class FlockMap(Widget):
    """The top-down map (see :mod:`groundstation.tui.mapview`) with a legend line."""

    DEFAULT_CSS = """
    FlockMap { width: 1fr; height: 1fr; min-width: 20; min-height: 4; text-wrap: nowrap; }
    """

    snapshot: reactive[StationSnapshot | None] = reactive(None, always_update=True)
    selected: reactive[int | None] = reactive(None)
    zoom: reactive[str] = reactive("auto")
    """``"all"``: fit the fence, obstacles and flock; ``"flock"``: the flock and the
    reference; ``"auto"``: all, unless a column would then span more than r_n (the
    ids would pile up), then the flock."""

    def current_grid(self) -> mapview.MapGrid | None:
        """The map as it is drawn at the widget's current size (None before data)."""
        snapshot = self.snapshot
        width, height = self.content_size.width, self.content_size.height
        if snapshot is None or width < 1 or height < 2:
            return None
        if self.zoom != "flock":
            grid = mapview.render_map(snapshot, width, height - 1, selected=self.selected)
            if self.zoom == "all" or grid.metres_per_column <= snapshot.r_sep_m:
                return grid
        return mapview.render_map(
            snapshot,
            width,
            height - 1,
            selected=self.selected,
            bounds=mapview.flock_bounds(snapshot),
        )

    def render(self) -> RenderResult:
        snapshot = self.snapshot
        grid = self.current_grid()
        if snapshot is None or grid is None:
            return Text("map: waiting for the first snapshot")
        text = Text(no_wrap=True, overflow="crop")
        for line, kinds in zip(grid.lines, grid.kinds, strict=True):
            start = 0
            for col in range(1, len(line) + 1):
                if col == len(line) or kinds[col] != kinds[start]:
                    style = _KIND_STYLES.get(kinds[start], "")
                    text.append(line[start:col], style=style)
                    start = col
            text.append("\n")
        has_fence = snapshot.fence_polygon_m is not None
        legend = mapview.legend(grid, has_fence=has_fence)
        text.append(f"{legend} [{self.zoom}]", style="dim")
        return text


class VehicleTable(DataTable[str]):
    """One row per vehicle; the selected one marked ``>`` (not focusable: keys are the app's)."""

    DEFAULT_CSS = """
    VehicleTable { height: auto; max-height: 12; }
    """

    snapshot: reactive[StationSnapshot | None] = reactive(None, always_update=True)
    selected: reactive[int | None] = reactive(None)

    def __init__(self, *, id: str | None = None) -> None:
        super().__init__(id=id, show_cursor=False, cursor_type="none", zebra_stripes=False)
        self.can_focus = False
        self._ids: tuple[str, ...] = ()

    def on_mount(self) -> None:
        self._add_columns(2)

    def _add_columns(self, id_width: int) -> None:
        for key, label in TABLE_COLUMNS:
            width = id_width if key == "id" else _COLUMN_WIDTHS.get(key)
            self.add_column(label, key=key, width=width)

    def watch_snapshot(self) -> None:
        self._update()

    def watch_selected(self) -> None:
        self._update()

    def _update(self) -> None:
        snapshot = self.snapshot
        if snapshot is None or not self.columns:
            return
        ids = tuple(v.vehicle_id for v in snapshot.vehicles)
        rows = [vehicle_row(v, i == self.selected) for i, v in enumerate(snapshot.vehicles)]
        if ids != self._ids:
            self.clear(columns=True)
            self._add_columns(max([2, *(len(vid) for vid in ids)]))
            for vid, row in zip(ids, rows, strict=True):
                self.add_row(*row, key=vid)
            self._ids = ids
            return
        for vid, row in zip(ids, rows, strict=True):
            for (key, _), value in zip(TABLE_COLUMNS, row, strict=True):
                if self.get_cell(vid, key) != value:
                    self.update_cell(vid, key, value)

    def row_text(self, vehicle_id: str) -> dict[str, str]:
        """A row's cells by column key (tests, tools)."""
        return {key: str(self.get_cell(vehicle_id, key)) for key, _ in TABLE_COLUMNS}


class StatsPanel(Static):
    """Controller statistics and the flock's separation and tracking figures."""

    DEFAULT_CSS = """
    StatsPanel { height: auto; }
    """

    snapshot: reactive[StationSnapshot | None] = reactive(None, always_update=True)

    def watch_snapshot(self, snapshot: StationSnapshot | None) -> None:
        if snapshot is None:
            self.update("controller: no data yet")
        else:
            self.update("\n".join(stats_lines(snapshot)))


class SeriesPlot(Widget):
    """A time series with an optional threshold line (r_n for the separation)."""

    DEFAULT_CSS = """
    SeriesPlot { height: 1fr; min-height: 4; text-wrap: nowrap; }
    """

    values: reactive[tuple[float, ...]] = reactive((), always_update=True)
    threshold: reactive[float | None] = reactive(None)

    def __init__(self, title: str, *, floor_zero: bool = False, id: str | None = None) -> None:
        super().__init__(id=id)
        self.title = title
        self.floor_zero = floor_zero

    def plot_lines(self) -> list[str]:
        """The plot as drawn at the widget's current size, title first."""
        width, height = self.content_size.width, self.content_size.height
        last = next((v for v in reversed(self.values) if math.isfinite(v)), math.nan)
        title = f"{self.title}  now {_num(last)}"
        if self.threshold is not None:
            title += f"  --- {self.threshold:g}"
        lines = [title[: max(width, 1)]]
        if height > 1:
            grid = render_series(
                self.values,
                width,
                height - 1,
                threshold=self.threshold,
                floor_zero=self.floor_zero,
            )
            lines.extend(grid.lines)
        return lines

    def render(self) -> RenderResult:
        lines = self.plot_lines()
        text = Text(no_wrap=True, overflow="crop")
        text.append(lines[0] + "\n", style="bold")
        text.append("\n".join(lines[1:]))
        return text


class EventLog(Widget):
    """The interlock events and operator commands, newest last."""

    DEFAULT_CSS = """
    EventLog { height: 1fr; min-height: 2; text-wrap: nowrap; text-overflow: ellipsis; }
    """

    TITLE: ClassVar[str] = "events"

    lines: reactive[tuple[str, ...]] = reactive((), always_update=True)

    def visible_lines(self) -> Sequence[str]:
        """The lines that fit, newest last (the title takes the first row)."""
        room = max(self.content_size.height - 1, 0)
        return self.lines[-room:] if room else ()

    def render(self) -> RenderResult:
        text = Text(no_wrap=True, overflow="ellipsis")
        text.append(f"{self.TITLE} ({len(self.lines)})", style="bold")
        for line in self.visible_lines():
            style = "bold" if line.startswith("!") else ""
            text.append("\n" + line, style=style)
        return text


__all__ = [
    "TABLE_COLUMNS",
    "EventLog",
    "FlockMap",
    "SeriesPlot",
    "StatsPanel",
    "VehicleTable",
    "stats_lines",
    "vehicle_row",
]
