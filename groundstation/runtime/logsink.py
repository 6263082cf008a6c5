"""The log thread: the only owner of a flight's MCAP writer.

Everything else posts records to it through a queue. It flushes the chunk in progress
at least once a second, so a crash of the station loses at most the last second.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from groundstation.control.types import StepRecord
from groundstation.log.mcap_log import FlightLogWriter


@dataclass(frozen=True, slots=True)
class _Event:
    topic: str
    payload: Mapping[str, Any]
    t_s: float


class _Close:
    pass


class LogSink:
    """A flight log written by its own thread.

    Args:
        path: The MCAP file to create.
        metadata: Run metadata (see :func:`~groundstation.log.mcap_log.run_metadata`).
        flush_interval_s: Longest time a record waits in memory before it is flushed.
    """

    def __init__(
        self, path: str | Path, metadata: Mapping[str, str], *, flush_interval_s: float = 1.0
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = FlightLogWriter(self.path, metadata=metadata, chunk_size=64 * 1024)
        self._queue: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._flush_s = flush_interval_s
        self.error: str | None = None
        self.records = 0
        self._thread = threading.Thread(target=self._run, name="log", daemon=True)
        self._thread.start()
        self._closed = False

    def step(self, record: StepRecord) -> None:
        """Post one control step (any thread)."""
        self._queue.put(record)

    def event(self, topic: str, payload: Mapping[str, Any], t_s: float) -> None:
        """Post a free-form JSON message on ``topic`` (any thread)."""
        self._queue.put(_Event(topic, dict(payload), t_s))

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, finish the file and end the thread (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_Close())
        self._thread.join(timeout_s)

    def _run(self) -> None:
        last_flush = time.monotonic()
        try:
            while True:
                try:
                    item = self._queue.get(timeout=self._flush_s)
                except queue.Empty:
                    item = None
                if isinstance(item, _Close):
                    break
                if isinstance(item, StepRecord):
                    self._write(lambda r=item: self._writer.write_step(r))
                elif isinstance(item, _Event):
                    self._write(lambda e=item: self._writer.write_event(e.topic, e.payload, e.t_s))
                now = time.monotonic()
                if now - last_flush >= self._flush_s:
                    self._writer.flush()
                    last_flush = now
        finally:
            self._writer.close()

    def _write(self, action: Any) -> None:
        try:
            action()
            self.records += 1
        except Exception as e:  # kept for the summary; the flight goes on
            if self.error is None:
                self.error = f"{type(e).__name__}: {e}"


__all__ = ["LogSink"]
