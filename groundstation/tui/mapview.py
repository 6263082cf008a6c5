"""The top-down map of the flock on a character grid (pure: no textual here).

Readable without colour: every thing drawn has its own character, and vehicles are
drawn as their ids.

====== ==========================================================
``v1``  a vehicle, at the position of its id's first character (nudged by a
        row, or to end there, when it would cover another vehicle's id)
``[v1]`` the selected vehicle
``*``   the reference position q_r
``+``   an obstacle's centre; ``o`` its ring of radius r_o (16)
``.``   a proximity-network link (4)
``#``   the geofence
====== ==========================================================

A character cell is about twice as tall as it is wide, so one row spans twice the
metres of one column; the scale (m per column) is picked from a 1-2-5 ladder so the
picture does not breathe as the flock moves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from groundstation.runtime.snapshot import StationSnapshot

# Kinds of cells, one letter each (the widget styles them; the text does not need it).
EMPTY: Final = " "
FENCE: Final = "f"
LINK: Final = "l"
OBSTACLE: Final = "o"
REFERENCE: Final = "r"
VEHICLE: Final = "v"
SELECTED: Final = "s"

CHARS: Final = {FENCE: "#", LINK: ".", OBSTACLE: "o", REFERENCE: "*"}
OBSTACLE_CENTRE: Final = "+"
ROW_ASPECT: Final = 2.0
"""Metres of one row over metres of one column (terminal cells are ~1:2)."""

_LADDER: Final = (1.0, 2.0, 2.5, 5.0)


@dataclass(frozen=True, slots=True)
class MapGrid:
    """A rendered map.

    Attributes:
        lines: ``height`` strings of ``width`` characters.
        kinds: Same shape; the kind letter of each cell (``EMPTY``, ``VEHICLE``, ...).
        metres_per_column: Scale of one column, m (one row is ``ROW_ASPECT`` times it).
        centre_m: (x, y) world point at the centre of the grid, m.
    """

    lines: tuple[str, ...]
    kinds: tuple[str, ...]
    metres_per_column: float
    centre_m: tuple[float, float]

    @property
    def text(self) -> str:
        """The grid as one string (rows joined by newlines)."""
        return "\n".join(self.lines)

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int]:
        """(column, row) where the world point (x, y) is drawn (may be off the grid)."""
        width = len(self.lines[0]) if self.lines else 0
        return _project(x_m, y_m, self.centre_m, self.metres_per_column, width, len(self.lines))


def _project(
    x_m: float,
    y_m: float,
    centre_m: tuple[float, float],
    scale: float,
    width: int,
    height: int,
) -> tuple[int, int]:
    """(column, row) of a world point: x to the right, y (north) up the screen."""
    col = round((x_m - centre_m[0]) / scale + (width - 1) / 2.0)
    row = round((centre_m[1] - y_m) / (ROW_ASPECT * scale) + (height - 1) / 2.0)
    return int(col), int(row)


def nice_scale(minimum: float) -> float:
    """Smallest value of the 1-2-2.5-5 ladder (× 10^k) that is >= ``minimum`` (> 0)."""
    if not math.isfinite(minimum) or minimum <= 0.0:
        return 1.0
    exponent = math.floor(math.log10(minimum))
    for base in (*_LADDER, 10.0):
        value = base * 10.0**exponent
        if value >= minimum * (1.0 - 1e-12):
            return value
    return 10.0 ** (exponent + 1)  # pragma: no cover - the ladder ends at 10


def _finite_xy(values: object) -> tuple[float, float] | None:
    if values is None:
        return None
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.size < 2 or not np.all(np.isfinite(arr[:2])):
        return None
    return float(arr[0]), float(arr[1])


def world_bounds(snapshot: StationSnapshot) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of everything on the map, m, with a margin."""
    xs: list[float] = []
    ys: list[float] = []

    def add(point: tuple[float, float] | None, pad: float = 0.0) -> None:
        if point is not None:
            xs.extend((point[0] - pad, point[0] + pad))
            ys.extend((point[1] - pad, point[1] + pad))

    for vehicle in snapshot.vehicles:
        add(_finite_xy(vehicle.position_enu_m), 0.5 * snapshot.r_sep_m)
    add(_finite_xy(snapshot.reference_position_m))
    for obstacle in snapshot.obstacles:
        add(_finite_xy(obstacle.position_m), float(obstacle.radius_m))
    if snapshot.fence_polygon_m is not None:
        for corner in np.asarray(snapshot.fence_polygon_m, dtype=np.float64):
            add(_finite_xy(corner))
    if not xs:
        return (-5.0, 5.0, -5.0, 5.0)
    return (min(xs), max(xs), min(ys), max(ys))


def flock_bounds(snapshot: StationSnapshot) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the vehicles and the reference, m, padded by r_c/2."""
    points = [_finite_xy(v.position_enu_m) for v in snapshot.vehicles]
    points.append(_finite_xy(snapshot.reference_position_m))
    xy = [p for p in points if p is not None]
    if not xy:
        return world_bounds(snapshot)
    pad = max(0.5 * snapshot.r_comm_m, snapshot.r_sep_m)
    xs, ys = [p[0] for p in xy], [p[1] for p in xy]
    return (min(xs) - pad, max(xs) + pad, min(ys) - pad, max(ys) + pad)


class _Canvas:
    """A mutable character grid, owned by one render call."""

    def __init__(self, width: int, height: int, scale: float, centre: tuple[float, float]):
        self.width, self.height = width, height
        self.scale, self.centre = scale, centre
        self.chars = [[" "] * width for _ in range(height)]
        self.kinds = [[EMPTY] * width for _ in range(height)]

    def cell(self, x_m: float, y_m: float) -> tuple[int, int]:
        return _project(x_m, y_m, self.centre, self.scale, self.width, self.height)

    def put(self, col: int, row: int, char: str, kind: str) -> None:
        if 0 <= col < self.width and 0 <= row < self.height:
            self.chars[row][col] = char
            self.kinds[row][col] = kind

    def text(self, col: int, row: int, text: str, kind: str) -> None:
        for offset, char in enumerate(text):
            self.put(col + offset, row, char, kind)

    def line(self, a: tuple[int, int], b: tuple[int, int], char: str, kind: str) -> None:
        """Bresenham from cell a to cell b, clipped to the grid."""
        (c0, r0), (c1, r1) = a, b
        if max(abs(c0), abs(c1), abs(r0), abs(r1)) > 10 * (self.width + self.height):
            return  # far off the grid: not worth walking
        dc, dr = abs(c1 - c0), -abs(r1 - r0)
        sc, sr = (1 if c0 < c1 else -1), (1 if r0 < r1 else -1)
        err = dc + dr
        while True:
            self.put(c0, r0, char, kind)
            if c0 == c1 and r0 == r1:
                return
            e2 = 2 * err
            if e2 >= dr:
                err += dr
                c0 += sc
            if e2 <= dc:
                err += dc
                r0 += sr

    def ring(self, centre: tuple[float, float], radius_m: float, char: str, kind: str) -> None:
        circumference_cells = 2.0 * math.pi * radius_m / self.scale
        points = max(16, int(4 * circumference_cells))
        angles = np.linspace(0.0, 2.0 * math.pi, points, endpoint=False)
        for angle in angles:
            x = centre[0] + radius_m * math.cos(angle)
            y = centre[1] + radius_m * math.sin(angle)
            self.put(*self.cell(x, y), char, kind)


def render_map(
    snapshot: StationSnapshot,
    width: int,
    height: int,
    *,
    selected: int | None = None,
    bounds: tuple[float, float, float, float] | None = None,
) -> MapGrid:
    """Draw the flock from above on a ``width`` × ``height`` character grid.

    Args:
        snapshot: What to draw (positions in world ENU, m).
        width: Columns (>= 1).
        height: Rows (>= 1).
        selected: Index of the vehicle to draw as ``[id]``, or None.
        bounds: World box to fit, (x_min, x_max, y_min, y_max) in m; default
            :func:`world_bounds` of the snapshot.

    Returns:
        The grid, its cell kinds and its scale.
    """
    width, height = max(int(width), 1), max(int(height), 1)
    x0, x1, y0, y1 = bounds if bounds is not None else world_bounds(snapshot)
    need = max(
        (x1 - x0) / max(width - 1, 1),
        (y1 - y0) / (ROW_ASPECT * max(height - 1, 1)),
        1e-3,
    )
    scale = nice_scale(need)
    # Centre on a multiple of a few cells so small moves do not shift everything.
    step_x, step_y = 4.0 * scale, 2.0 * ROW_ASPECT * scale
    centre = (
        step_x * round(0.5 * (x0 + x1) / step_x),
        step_y * round(0.5 * (y0 + y1) / step_y),
    )
    # If rounding the centre pushed a side off the grid, fall back to the exact centre.
    half_w, half_h = 0.5 * (width - 1) * scale, 0.5 * (height - 1) * ROW_ASPECT * scale
    if x0 < centre[0] - half_w or x1 > centre[0] + half_w:
        centre = (0.5 * (x0 + x1), centre[1])
    if y0 < centre[1] - half_h or y1 > centre[1] + half_h:
        centre = (centre[0], 0.5 * (y0 + y1))
    canvas = _Canvas(width, height, scale, centre)

    if snapshot.fence_polygon_m is not None:
        corners = [
            p
            for p in (_finite_xy(c) for c in np.asarray(snapshot.fence_polygon_m, dtype=float))
            if p is not None
        ]
        for corner, following in zip(corners, corners[1:] + corners[:1], strict=True):
            canvas.line(canvas.cell(*corner), canvas.cell(*following), CHARS[FENCE], FENCE)

    positions = [_finite_xy(v.position_enu_m) for v in snapshot.vehicles]
    for i, j in snapshot.edges:
        if 0 <= i < len(positions) and 0 <= j < len(positions):
            a, b = positions[i], positions[j]
            if a is not None and b is not None:
                canvas.line(canvas.cell(*a), canvas.cell(*b), CHARS[LINK], LINK)

    for obstacle in snapshot.obstacles:
        centre_o = _finite_xy(obstacle.position_m)
        if centre_o is None:
            continue
        if obstacle.radius_m / scale >= 1.0:
            canvas.ring(centre_o, float(obstacle.radius_m), CHARS[OBSTACLE], OBSTACLE)
        canvas.put(*canvas.cell(*centre_o), OBSTACLE_CENTRE, OBSTACLE)

    reference = _finite_xy(snapshot.reference_position_m)
    if reference is not None:
        canvas.put(*canvas.cell(*reference), CHARS[REFERENCE], REFERENCE)

    labels: list[tuple[int, str, str, int, int]] = []  # index, text, kind, col, row
    for i, position in enumerate(positions):
        if position is not None:
            col, row = canvas.cell(*position)
            vid = snapshot.vehicles[i].vehicle_id
            if i == selected:
                labels.append((i, f"[{vid}]", SELECTED, col - 1, row))
            else:
                labels.append((i, vid, VEHICLE, col, row))
    # The selected label is reserved first and drawn last, so it is never covered; any
    # other label that would cover one already placed is nudged: ended at its vehicle,
    # or moved a row up or down.
    labels.sort(key=lambda item: item[0] != selected)
    taken: set[tuple[int, int]] = set()
    placed: list[tuple[str, str, int, int]] = []
    for i, label, kind, col, row in labels:
        candidates = [(col, row)]
        if i != selected:
            candidates += [(col - len(label) + 1, row), (col, row - 1), (col, row + 1)]
        for c0, r0 in candidates:
            if not {(c0 + k, r0) for k in range(len(label))} & taken:
                break
        else:
            c0, r0 = candidates[0]
        taken |= {(c0 + k, r0) for k in range(len(label))}
        placed.append((label, kind, c0, r0))
    for label, kind, c0, r0 in reversed(placed):
        canvas.text(c0, r0, label, kind)

    return MapGrid(
        lines=tuple("".join(row) for row in canvas.chars),
        kinds=tuple("".join(row) for row in canvas.kinds),
        metres_per_column=scale,
        centre_m=(float(centre[0]), float(centre[1])),
    )


def legend(grid: MapGrid, *, has_fence: bool) -> str:
    """One line explaining the map's scale and characters."""
    parts = [f"{grid.metres_per_column:g} m/col", "*ref", "o obst", ".link"]
    if has_fence:
        parts.append("#fence")
    return " ".join(parts)


def find_label(grid: MapGrid, text: str) -> Sequence[tuple[int, int]]:
    """(column, row) of every occurrence of ``text`` in the grid (tests, tools)."""
    hits = []
    for row, line in enumerate(grid.lines):
        start = line.find(text)
        while start >= 0:
            hits.append((start, row))
            start = line.find(text, start + 1)
    return hits


__all__ = [
    "MapGrid",
    "find_label",
    "flock_bounds",
    "legend",
    "nice_scale",
    "render_map",
    "world_bounds",
]
