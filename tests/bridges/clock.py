"""A station clock for the bridge tests that moves only when the test moves it."""

from __future__ import annotations


class ManualClock:
    """The station clock (s) of a bridge or link under test: it stands still until the
    test sets or advances it, so that what the link does at a given station time does
    not depend on how fast the machine runs it."""

    def __init__(self, start_s: float = 1000.0) -> None:
        self.now_s = start_s

    def __call__(self) -> float:
        return self.now_s

    def advance(self, dt_s: float) -> None:
        self.now_s += dt_s
