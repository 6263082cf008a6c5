"""The station's figures of a flight, in memory that does not grow with its length.

A flight of an hour at 10 Hz is 36 000 cycles, and its pose-to-setpoint latencies are
one per vehicle and cycle: lists of every sample grow without bound. A :class:`Spread`
keeps a histogram on log-spaced bins instead (200 a decade, from 1 µs to 1000 s): its
percentiles are within 0.6 % of the exact ones (the geometric middle of a bin 1.2 %
wide), its maximum and last value are exact, and its size is fixed. :class:`FlightFigures`
holds the station's spreads and its separation counts.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

__all__ = ["FlightFigures", "Spread"]

_BINS_PER_DECADE = 200
_LOW_MS = 1e-3  # 1 µs
_DECADES = 9  # to 1e6 ms


class Spread:
    """A distribution of non-negative samples (ms) in fixed memory.

    Args:
        recent: How many of the latest samples :meth:`recent_median` looks at.
    """

    def __init__(self, recent: int = 20) -> None:
        self._counts = np.zeros(_BINS_PER_DECADE * _DECADES + 2, dtype=np.int64)
        self._recent: deque[float] = deque(maxlen=recent)
        self.count = 0
        self.max = math.nan
        self.last = math.nan

    def add(self, value_ms: float) -> None:
        """Count one sample; a non-finite one is refused (ValueError), a negative one
        counts as 0."""
        if not math.isfinite(value_ms):
            raise ValueError(f"a spread takes finite samples, got {value_ms}")
        v = max(float(value_ms), 0.0)
        self._counts[self._bin(v)] += 1
        self._recent.append(v)
        self.count += 1
        self.max = v if self.count == 1 else max(self.max, v)
        self.last = v

    @staticmethod
    def _bin(v: float) -> int:
        if v < _LOW_MS:
            return 0  # below the first bin (0 included)
        b = 1 + math.floor(_BINS_PER_DECADE * math.log10(v / _LOW_MS))
        return min(b, _BINS_PER_DECADE * _DECADES + 1)

    @staticmethod
    def _value(b: int) -> float:
        """The value a sample in bin ``b`` stands for: the bin's geometric middle."""
        if b == 0:
            return 0.0
        return _LOW_MS * 10.0 ** ((b - 0.5) / _BINS_PER_DECADE)

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0..100); nan with no samples; never above :attr:`max`."""
        if self.count == 0:
            return math.nan
        rank = max(1, math.ceil(q / 100.0 * self.count))  # the nearest-rank percentile
        b = int(np.searchsorted(np.cumsum(self._counts), rank))
        return min(self._value(b), self.max)

    def summary(self) -> tuple[float, float, float]:
        """(p50, p99, max); all nan with no samples."""
        return (self.percentile(50.0), self.percentile(99.0), self.max)

    def recent_median(self) -> float:
        """The median of the latest samples (nan with none)."""
        return float(np.median(self._recent)) if self._recent else math.nan


class FlightFigures:
    """What the station measures of a flight, cycle by cycle, for its summary.

    Attributes:
        lateness: How late each cycle started, ms.
        compute: Each DMPC step's time, ms.
        latency: Each setpoint's age of the pose it came from, ms.
        missed: Cycles that ended after their deadline.
        min_separation_m: Closest two flying vehicles came (inf before two flew).
        violations: Cycles with two flying vehicles below the floor.
        min_obstacle_m: Closest a flying vehicle came to a mission obstacle's centre.
    """

    def __init__(self) -> None:
        self.lateness = Spread()
        self.compute = Spread()
        self.latency = Spread()
        self.missed = 0
        self.min_separation_m = math.inf
        self.violations = 0
        self.min_obstacle_m = math.inf

    def separation(self, distance_m: float, floor_m: float) -> None:
        """The closest pair of one cycle."""
        self.min_separation_m = min(self.min_separation_m, distance_m)
        if distance_m < floor_m:
            self.violations += 1

    def obstacle(self, distance_m: float) -> None:
        """The closest vehicle to an obstacle in one cycle."""
        self.min_obstacle_m = min(self.min_obstacle_m, distance_m)
