"""The station's flight figures: bounded memory, percentiles within a bin of exact."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.runtime.cycle_stats import FlightFigures, Spread

_MS = st.floats(0.0, 5e5, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(values=st.lists(_MS, min_size=1, max_size=400), q=st.sampled_from([1.0, 50.0, 99.0]))
def test_a_percentile_is_the_nearest_rank_one_to_within_its_bin(
    values: list[float], q: float
) -> None:
    s = Spread()
    for v in values:
        s.add(v)
    exact = float(np.percentile(values, q, method="inverted_cdf"))  # the nearest rank
    got = s.percentile(q)
    assert got <= s.max == max(values)
    if exact < 1e-3:
        assert got <= 1e-3  # the bin below a microsecond
    else:
        assert got == pytest.approx(exact, rel=0.006)


def test_its_memory_does_not_grow_with_the_flight() -> None:
    s = Spread()
    size = s._counts.nbytes
    rng = np.random.default_rng(1)
    for v in rng.lognormal(3.0, 1.0, 200_000):  # an hour of 10 vehicles at 10 Hz, and more
        s.add(float(v))
    assert s._counts.nbytes == size and len(s._recent) == 20
    assert s.count == 200_000 and math.isfinite(s.summary()[1])


def test_empty_is_nan_and_a_bad_sample_is_refused() -> None:
    s = Spread()
    assert all(math.isnan(x) for x in s.summary()) and math.isnan(s.recent_median())
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="finite"):
            s.add(bad)
    s.add(-3.0)  # a clock step back: counted as 0
    assert s.max == 0.0 and s.last == 0.0 and s.percentile(50.0) == 0.0


def test_the_latest_samples_give_the_recent_median() -> None:
    s = Spread(recent=3)
    for v in (100.0, 1.0, 2.0, 3.0):
        s.add(v)
    assert s.recent_median() == 2.0 and s.max == 100.0 and s.last == 3.0


def test_separations_count_the_cycles_below_the_floor() -> None:
    f = FlightFigures()
    for d in (2.0, 1.3, 1.6, 1.2):
        f.separation(d, 1.4)
    f.obstacle(3.0)
    f.obstacle(2.5)
    assert (f.min_separation_m, f.violations, f.min_obstacle_m) == (1.2, 2, 2.5)
