"""A flight log's channels as CSV files: one file per channel, flattened columns.

``groundstation export LOG.mcap --csv DIR`` writes, for a log from ``simulate`` or
``run``:

- ``flock_state.csv``: ``k, t, id, x, y[, z], vx, vy[, vz], ux, uy[, uz], fallback``,
  one row per vehicle and step (m, m/s, m/s², world ENU);
- ``flock_reference.csv``: ``k, t, x, y, vx, vy``; ``flock_obstacles.csv``: one row
  per obstacle and step with ``radius``; ``flock_graph.csv``: one row per edge
  ``i, j`` and step;
- ``control_stats.csv``: the fields of ``/control/stats``, one row per step;
- every other channel (``/station/interlocks``, ``/station/vehicles``, ...) flattened
  generically: ``t`` (s since the start of the run), then the payload's keys, nested
  objects joined with dots (``position.0``), one row per element when the payload
  holds one list of objects (``/station/vehicles`` gives one row per vehicle).

The file of a topic is named after it (``/station/interlocks`` →
``station_interlocks.csv``). ``/foxglove/scene`` is a drawing of the other channels
and is left out unless asked for. Missing and non-finite values are empty cells;
booleans are ``true``/``false``.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from groundstation.log.mcap_log import (
    TOPIC_GRAPH,
    TOPIC_OBSTACLES,
    TOPIC_REFERENCE,
    TOPIC_SCENE,
    TOPIC_STATE,
    iter_channel_messages,
    read_run_metadata,
)

Row = dict[str, Any]

# Vector fields of the step channels get axis names instead of indices.
_AXES: Final = ("x", "y", "z")
_VECTOR_PREFIX: Final = {"position": "", "velocity": "v", "input": "u"}
# Header of a step channel that has no row at all (no edges ever, no obstacles).
_EMPTY_COLUMNS: Final = {
    TOPIC_GRAPH: ("k", "t", "i", "j"),
    TOPIC_OBSTACLES: ("k", "t", "id", "x", "y", "vx", "vy", "radius"),
}


@dataclass(frozen=True, slots=True)
class ExportedChannel:
    """One CSV file written by :func:`export_csv`.

    Attributes:
        topic: The channel.
        path: The file.
        columns: Its header.
        rows: Data rows written (not counting the header).
    """

    topic: str
    path: Path
    columns: tuple[str, ...]
    rows: int


def csv_name(topic: str) -> str:
    """File name of a topic's CSV: ``/station/interlocks`` → ``station_interlocks.csv``."""
    stem = "_".join(part for part in topic.strip("/").split("/") if part)
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in stem)
    return f"{safe or 'channel'}.csv"


def _cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return ""
    return value


def _is_scalar(value: Any) -> bool:
    return value is None or isinstance(value, str | int | float | bool)


def flatten(value: Any, prefix: str = "") -> Row:
    """A JSON value as flat columns: objects joined with dots, scalar lists indexed.

    A list holding objects or lists is kept whole as a JSON string in one column.

    Args:
        value: A decoded JSON value.
        prefix: Column name of ``value`` itself ("" at the top).
    """
    if isinstance(value, Mapping):
        out: Row = {}
        for key, item in value.items():
            out.update(flatten(item, f"{prefix}.{key}" if prefix else str(key)))
        return out
    if isinstance(value, list):
        if all(_is_scalar(item) for item in value):
            return {f"{prefix}.{i}" if prefix else str(i): item for i, item in enumerate(value)}
        return {prefix or "value": json.dumps(value, separators=(",", ":"))}
    return {prefix or "value": value}


def _step_element(element: Mapping[str, Any]) -> Row:
    """One vehicle or obstacle of a step channel, with x, y, vx, ... columns."""
    out: Row = {}
    for key, item in element.items():
        if key in _VECTOR_PREFIX and isinstance(item, list):
            letter = _VECTOR_PREFIX[key]
            for axis, component in zip(_AXES, item, strict=False):
                out[f"{letter}{axis}"] = component
        else:
            out.update(flatten(item, str(key)))
    return out


def _step_rows(topic: str, payload: Mapping[str, Any]) -> list[Row]:
    head = {"k": payload.get("k"), "t": payload.get("t")}
    if topic == TOPIC_STATE:
        return [{**head, **_step_element(v)} for v in payload.get("vehicles", [])]
    if topic == TOPIC_OBSTACLES:
        return [{**head, **_step_element(o)} for o in payload.get("obstacles", [])]
    if topic == TOPIC_GRAPH:
        return [{**head, "i": edge[0], "j": edge[1]} for edge in payload.get("edges", [])]
    # /flock/reference: position and velocity of the reference itself.
    return [{**head, **_step_element({k: v for k, v in payload.items() if k not in head})}]


def _generic_rows(payload: Any, t_s: float) -> list[Row]:
    """Rows of a free-form event: exploded over its one list of objects, if it has one."""
    if not isinstance(payload, Mapping):
        return [{"t": t_s, **flatten(payload)}]
    head: Row = {"k": payload["k"]} if "k" in payload else {}
    head["t"] = payload.get("t", t_s)
    lists = [
        key
        for key, item in payload.items()
        if isinstance(item, list) and item and all(isinstance(e, Mapping) for e in item)
    ]
    if len(lists) != 1:
        return [{**head, **flatten({k: v for k, v in payload.items() if k not in head})}]
    key = lists[0]
    scalars = flatten({k: v for k, v in payload.items() if k not in head and k != key})
    rows = []
    for element in payload[key]:
        fields = flatten(element)
        clash = set(fields) & (set(scalars) | set(head))
        if clash:
            fields = flatten(element, key)
        rows.append({**head, **scalars, **fields})
    return rows


def channel_rows(topic: str, payload: Any, t_s: float) -> list[Row]:
    """The CSV rows of one message (pure).

    Args:
        topic: Its channel.
        payload: The decoded JSON.
        t_s: Its log time as run time, s (used when the payload has no ``t``).
    """
    if topic in (TOPIC_STATE, TOPIC_OBSTACLES, TOPIC_GRAPH, TOPIC_REFERENCE) and isinstance(
        payload, Mapping
    ):
        return _step_rows(topic, payload)
    return _generic_rows(payload, t_s)


def _columns(rows: Iterable[Row]) -> tuple[str, ...]:
    seen: dict[str, None] = {}
    for row in rows:
        for key in row:
            seen.setdefault(key, None)
    return tuple(seen)


def _messages(path: Path, include_scene: bool) -> Iterator[tuple[str, float, Any]]:
    start_ns = int(read_run_metadata(path).get("log.start_time_ns", "0") or 0)
    for message in iter_channel_messages(path):
        if message.topic == TOPIC_SCENE and not include_scene:
            continue
        yield message.topic, (message.log_time_ns - start_ns) * 1e-9, message.payload


def export_csv(
    log_path: str | Path, out_dir: str | Path, *, include_scene: bool = False
) -> list[ExportedChannel]:
    """Write every channel of a log as a CSV file in ``out_dir`` (created if needed).

    Args:
        log_path: The MCAP flight log.
        out_dir: Folder for the files; existing files of the same names are replaced.
        include_scene: Also write ``/foxglove/scene`` (generically flattened).

    Returns:
        One entry per file, in topic order.

    Raises:
        LogFormatError: The log is not a readable MCAP file of JSON channels.
        OSError: A file cannot be read or written.
    """
    log_path, out_dir = Path(log_path), Path(out_dir)
    rows_by_topic: dict[str, list[Row]] = {}
    for topic, t_s, payload in _messages(log_path, include_scene):
        rows_by_topic.setdefault(topic, []).extend(channel_rows(topic, payload, t_s))
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for topic in sorted(rows_by_topic):
        rows = rows_by_topic[topic]
        columns = _columns(rows) or _EMPTY_COLUMNS.get(topic, ("t",))
        path = out_dir / csv_name(topic)
        with open(path, "w", newline="", encoding="utf-8") as stream:
            writer = csv.writer(stream)
            writer.writerow(columns)
            for row in rows:
                writer.writerow([_cell(row.get(c)) for c in columns])
        written.append(ExportedChannel(topic, path, columns, len(rows)))
    return written


__all__ = ["ExportedChannel", "channel_rows", "csv_name", "export_csv", "flatten"]
