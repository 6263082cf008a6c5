"""Suite-wide: the tests that load every CPU on purpose run alone.

The CPU-hog flights (``tests/runtime/test_cpu_hog.py``, marker ``cpu_hog``) start a busy
process on every CPU. With the suite split over pytest-xdist workers, whatever another
worker runs meanwhile is starved too (in one CI run the paper's experiment flew 74 of its
250 flocking cycles beside them). So every test holds a shared lock on one file while it
runs, and a CPU-hog test an exclusive one: the hog tests wait for the others in flight
to end, and the others wait for the hogs. The hog module takes the exclusive lock once
for all its tests (``cpus_alone``), so a worker waits for it once.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

_LOCK = Path(tempfile.gettempdir()) / (
    f"groundstation-tests-{os.environ.get('PYTEST_XDIST_TESTRUNUID', os.getpid())}.cpu-lock"
)


_alone_here = False  # this worker holds the exclusive lock (the CPU-hog module's fixture)


@contextmanager
def _cpus(alone: bool) -> Iterator[None]:
    # A gate in front of the lock gives a waiting CPU-hog test the way: the others stop
    # at the gate while it waits, so it waits for the tests in flight only (never for a
    # stream of new ones, past its timeout).
    with _LOCK.with_suffix(".gate").open("a") as gate, _LOCK.open("a") as lock:
        if alone:
            fcntl.flock(gate, fcntl.LOCK_EX)
            fcntl.flock(lock, fcntl.LOCK_EX)
        else:
            fcntl.flock(gate, fcntl.LOCK_SH)
            fcntl.flock(lock, fcntl.LOCK_SH)
            fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
            if alone:
                fcntl.flock(gate, fcntl.LOCK_UN)


@pytest.fixture(scope="module")
def cpus_alone() -> Iterator[None]:
    """The whole module runs alone: one wait for the tests in flight on the other
    workers, not one per test (``tests/runtime/test_cpu_hog.py``; its tests share an
    xdist group, so they run one after another on one worker)."""
    global _alone_here
    with _cpus(alone=True):
        _alone_here = True
        try:
            yield
        finally:
            _alone_here = False


@pytest.fixture(autouse=True)
def _cpus_shared_or_alone(request: pytest.FixtureRequest) -> Iterator[None]:
    if _alone_here:  # this worker already runs alone
        yield
        return
    alone = request.node.get_closest_marker("cpu_hog") is not None
    with _cpus(alone):
        yield
