"""Time series on a character grid, with an optional threshold line (pure).

Readable without colour: samples are ``*``, samples below the threshold are ``x``,
the threshold (r_n for the separation plot) is a row of ``-``; the left margin holds
the axis values.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

POINT: Final = "*"
LOW_POINT: Final = "x"
THRESHOLD: Final = "-"
AXIS_WIDTH: Final = 6


@dataclass(frozen=True, slots=True)
class PlotGrid:
    """A rendered plot.

    Attributes:
        lines: ``height`` strings of ``width`` characters.
        y_min: Value at the bottom row.
        y_max: Value at the top row.
        threshold_row: Row of the threshold line, or None (none given or off the plot).
    """

    lines: tuple[str, ...]
    y_min: float
    y_max: float
    threshold_row: int | None


def _axis_label(value: float) -> str:
    text = f"{value:.3g}"
    return text[: AXIS_WIDTH - 1].rjust(AXIS_WIDTH - 1) + "|"


def render_series(
    values: Sequence[float],
    width: int,
    height: int,
    *,
    threshold: float | None = None,
    floor_zero: bool = False,
) -> PlotGrid:
    """The last samples of a series, one column each, newest on the right.

    Args:
        values: Samples, oldest first; non-finite ones leave their column empty.
        width: Columns including the axis margin (>= AXIS_WIDTH + 1 to show data).
        height: Rows (>= 1).
        threshold: Draw this value as a line of ``-`` and mark samples below it ``x``.
        floor_zero: Start the axis at 0 (for non-negative quantities).
    """
    width, height = max(int(width), 1), max(int(height), 1)
    plot_w = max(width - AXIS_WIDTH, 0)
    samples = list(values)[-plot_w:] if plot_w else []
    finite = [v for v in samples if math.isfinite(v)]
    bounds = [*finite, *([threshold] if threshold is not None and math.isfinite(threshold) else [])]
    lo = min(bounds) if bounds else 0.0
    hi = max(bounds) if bounds else 1.0
    if floor_zero:
        lo = min(lo, 0.0)
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 0.05 * (hi - lo)
    lo, hi = (lo if floor_zero and lo == 0.0 else lo - pad), hi + pad

    def row_of(value: float) -> int:
        if height == 1:
            return 0
        return round((hi - value) / (hi - lo) * (height - 1))

    grid = [[" "] * plot_w for _ in range(height)]
    threshold_row = None
    if threshold is not None and math.isfinite(threshold):
        threshold_row = row_of(threshold)
        for col in range(plot_w):
            grid[threshold_row][col] = THRESHOLD
    offset = plot_w - len(samples)
    for i, value in enumerate(samples):
        if not math.isfinite(value):
            continue
        below = threshold is not None and value < threshold
        grid[row_of(value)][offset + i] = LOW_POINT if below else POINT
    lines = []
    for row in range(height):
        if row == 0:
            margin = _axis_label(hi)
        elif row == height - 1:
            margin = _axis_label(lo)
        elif row == threshold_row:
            margin = _axis_label(threshold if threshold is not None else 0.0)
        else:
            margin = " " * (AXIS_WIDTH - 1) + "|"
        lines.append((margin + "".join(grid[row]))[:width].ljust(width))
    return PlotGrid(tuple(lines), lo, hi, threshold_row)


__all__ = ["PlotGrid", "render_series"]
