"""Flight logs as MCAP files: one JSON message per channel and control step.

A run is written by :class:`FlightLogWriter` and read back into arrays by
:func:`read_flight_log`. Every channel is JSON with a ``jsonschema`` schema, so a log
opens in Foxglove without plugins; ``/foxglove/scene`` uses the well-known schema
name ``foxglove.SceneUpdate`` and shows the flock in the 3-D panel. The format is
described channel by channel in ``docs/log-format.md``.

All positions and velocities are in the world frame (ENU, z up), metres and seconds.
Message times (MCAP ``log_time`` and ``publish_time``) are ``start_time_ns + t_s``:
the wall-clock time the writer was created plus the run time of the step, so a
player shows the steps in order and at their real pace.

Everything the writer refuses (missing run metadata, a step that does not fit the
log, a payload that is not JSON) and every file the reader cannot use raises
:class:`~groundstation.errors.LogFormatError`; errors of the ``mcap`` library are
re-raised as that class with ``raise ... from``.
"""

from __future__ import annotations

import json
import math
import struct
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import IO, Any, Final, NamedTuple

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Message as McapMessage
from mcap.records import Metadata as McapMetadata
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from groundstation import __version__
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.types import (
    ControlStats,
    FloatArray,
    Obstacle,
    Reference,
    StepRecord,
    frozen_array,
)
from groundstation.errors import LogFormatError

__all__ = [
    "FORMAT_VERSION",
    "REQUIRED_METADATA",
    "TOPIC_GRAPH",
    "TOPIC_OBSTACLES",
    "TOPIC_REFERENCE",
    "TOPIC_SCENE",
    "TOPIC_STATE",
    "TOPIC_STATS",
    "FlightLog",
    "FlightLogWriter",
    "flight_log_from_records",
    "read_flight_log",
    "run_metadata",
]

FORMAT_VERSION: Final = "1"
"""Version of the channel layout, stored as ``log.format_version`` in the run metadata."""

TOPIC_STATE: Final = "/flock/state"
TOPIC_REFERENCE: Final = "/flock/reference"
TOPIC_OBSTACLES: Final = "/flock/obstacles"
TOPIC_GRAPH: Final = "/flock/graph"
TOPIC_STATS: Final = "/control/stats"
TOPIC_SCENE: Final = "/foxglove/scene"

METADATA_NAME: Final = "run"
"""Name of the MCAP metadata record that holds the run description."""

REQUIRED_METADATA: Final = (
    "r_sep_m",
    "r_comm_m",
    "r_obs_m",
    "max_speed_mps",
    "max_accel_mps2",
    "sample_time_s",
)
"""Run-metadata keys the writer insists on; each must parse as a positive finite float."""

_STEP_TOPICS: Final = (TOPIC_STATE, TOPIC_REFERENCE, TOPIC_OBSTACLES, TOPIC_GRAPH, TOPIC_STATS)
_RESERVED_TOPICS: Final = frozenset((*_STEP_TOPICS, TOPIC_SCENE))
_WORLD_FRAME: Final = "world"

JsonDict = dict[str, Any]
Rgba = tuple[float, float, float, float]


# --------------------------------------------------------------------------- schemas


def _number_or_null() -> JsonDict:
    # Non-finite floats are not JSON: they are written as null and read back as NaN.
    return {"type": ["number", "null"]}


def _vector_schema(description: str) -> JsonDict:
    return {
        "type": "array",
        "items": _number_or_null(),
        "minItems": 2,
        "maxItems": 3,
        "description": description,
    }


def _object(
    title: str,
    properties: JsonDict,
    *,
    description: str = "",
    required: Iterable[str] | None = None,
) -> JsonDict:
    schema: JsonDict = {
        "title": title,
        "type": "object",
        "properties": properties,
        "required": list(properties) if required is None else list(required),
        "additionalProperties": False,
    }
    if description:
        schema["description"] = description
    return schema


_T_SCHEMA: Final = {"type": "number", "description": "Run time of the step k T_s in s"}
_K_SCHEMA: Final = {"type": "integer", "minimum": 0, "description": "Sample index k"}

STATE_SCHEMA: Final = _object(
    "groundstation.FlockState",
    {
        "k": _K_SCHEMA,
        "t": _T_SCHEMA,
        "vehicles": {
            "type": "array",
            "items": _object(
                "groundstation.VehicleState",
                {
                    "id": {"type": "integer", "minimum": 0},
                    "position": _vector_schema("Position q_i in m, world ENU"),
                    "velocity": _vector_schema("Velocity p_i in m/s, world ENU"),
                    "input": _vector_schema("Input u_i applied from k to k+1 in m/s², world ENU"),
                    "fallback": {"type": "boolean"},
                },
            ),
        },
    },
    description="Measured state and applied input of every vehicle at sample k",
)

REFERENCE_SCHEMA: Final = _object(
    "groundstation.Reference",
    {
        "k": _K_SCHEMA,
        "t": _T_SCHEMA,
        "position": _vector_schema("Reference position q_r in m, world ENU"),
        "velocity": _vector_schema("Reference velocity p_r in m/s, world ENU"),
    },
    description="Common flock reference x_r(k)",
)

OBSTACLES_SCHEMA: Final = _object(
    "groundstation.Obstacles",
    {
        "k": _K_SCHEMA,
        "t": _T_SCHEMA,
        "obstacles": {
            "type": "array",
            "items": _object(
                "groundstation.Obstacle",
                {
                    "id": {"type": "integer", "minimum": 0},
                    "position": _vector_schema("Obstacle position q_o in m, world ENU"),
                    "velocity": _vector_schema("Obstacle velocity in m/s, world ENU"),
                    "radius": {
                        "type": "number",
                        "minimum": 0,
                        "description": "Required vehicle-obstacle distance r_o in m",
                    },
                },
            ),
        },
    },
    description="Obstacles known to the controller at sample k",
)

GRAPH_SCHEMA: Final = _object(
    "groundstation.ProximityGraph",
    {
        "k": _K_SCHEMA,
        "t": _T_SCHEMA,
        "edges": {
            "type": "array",
            "items": {
                "type": "array",
                "items": {"type": "integer", "minimum": 0},
                "minItems": 2,
                "maxItems": 2,
            },
            "description": "Proximity-network edges [i, j], i < j (4)",
        },
    },
    description="Proximity network E(k)",
)

STATS_SCHEMA: Final = _object(
    "groundstation.ControlStats",
    {
        "k": _K_SCHEMA,
        "t": _T_SCHEMA,
        "iterations": {"type": "integer", "minimum": 0},
        "residual": _number_or_null(),
        "converged": {"type": "boolean"},
        "compute_ms": _number_or_null(),
        "solver_ms": _number_or_null(),
        "fallbacks": {"type": "integer", "minimum": 0},
        "infeasible": {"type": "integer", "minimum": 0},
        "filtered": {"type": "integer", "minimum": 0},
        "kept": {"type": "integer", "minimum": 0},
        "relaxed": {"type": "integer", "minimum": 0},
        "separation_bound_m": _number_or_null(),
    },
    description="Cost and outcome of the control step at sample k",
    # The safety filter's counts came in format 1 too, later: older logs lack them.
    required=(
        "k",
        "t",
        "iterations",
        "residual",
        "converged",
        "compute_ms",
        "solver_ms",
        "fallbacks",
        "infeasible",
    ),
)

EVENT_SCHEMA: Final = {"type": "object"}
EVENT_SCHEMA_NAME: Final = "groundstation.Event"


# Foxglove's well-known foxglove.SceneUpdate, restated from the published jsonschema
# (github.com/foxglove/foxglove-sdk, schemas/jsonschema/SceneUpdate.json) without the
# optional message_id/lineage fields. Unlike our own schemas, unknown keys are allowed.


def _fg_object(title: str, properties: JsonDict, required: Iterable[str] | None = None) -> JsonDict:
    return {
        "title": title,
        "type": "object",
        "properties": properties,
        "required": list(properties if required is None else required),
    }


def _fg_time() -> JsonDict:
    return {
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
    }


def _fg_duration() -> JsonDict:
    return {
        "type": "object",
        "title": "duration",
        "properties": {
            "sec": {"type": "integer"},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
    }


def _fg_xyz(title: str) -> JsonDict:
    return _fg_object(title, {axis: {"type": "number"} for axis in "xyz"})


def _fg_pose() -> JsonDict:
    quaternion = _fg_object("foxglove.Quaternion", {axis: {"type": "number"} for axis in "xyzw"})
    return _fg_object(
        "foxglove.Pose", {"position": _fg_xyz("foxglove.Vector3"), "orientation": quaternion}
    )


def _fg_color() -> JsonDict:
    return _fg_object("foxglove.Color", {channel: {"type": "number"} for channel in "rgba"})


def _fg_array(items: JsonDict) -> JsonDict:
    return {"type": "array", "items": items}


def _fg_indices() -> JsonDict:
    return _fg_array({"type": "integer", "minimum": 0})


def _fg_enum(title: str, names: Sequence[str]) -> JsonDict:
    return {"title": title, "oneOf": [{"title": n, "const": i} for i, n in enumerate(names)]}


def _scene_update_schema() -> JsonDict:
    number = {"type": "number"}
    boolean = {"type": "boolean"}
    string = {"type": "string"}
    arrow = _fg_object(
        "foxglove.ArrowPrimitive",
        {
            "pose": _fg_pose(),
            "shaft_length": number,
            "shaft_diameter": number,
            "head_length": number,
            "head_diameter": number,
            "color": _fg_color(),
        },
    )
    cube = _fg_object(
        "foxglove.CubePrimitive",
        {"pose": _fg_pose(), "size": _fg_xyz("foxglove.Vector3"), "color": _fg_color()},
    )
    sphere = _fg_object(
        "foxglove.SpherePrimitive",
        {"pose": _fg_pose(), "size": _fg_xyz("foxglove.Vector3"), "color": _fg_color()},
    )
    cylinder = _fg_object(
        "foxglove.CylinderPrimitive",
        {
            "pose": _fg_pose(),
            "size": _fg_xyz("foxglove.Vector3"),
            "bottom_scale": number,
            "top_scale": number,
            "color": _fg_color(),
        },
    )
    line = _fg_object(
        "foxglove.LinePrimitive",
        {
            "type": _fg_enum("foxglove.LineType", ("LINE_STRIP", "LINE_LOOP", "LINE_LIST")),
            "pose": _fg_pose(),
            "thickness": number,
            "scale_invariant": boolean,
            "points": _fg_array(_fg_xyz("foxglove.Point3")),
            "color": _fg_color(),
            "colors": _fg_array(_fg_color()),
            "indices": _fg_indices(),
        },
    )
    triangles = _fg_object(
        "foxglove.TriangleListPrimitive",
        {
            "pose": _fg_pose(),
            "points": _fg_array(_fg_xyz("foxglove.Point3")),
            "color": _fg_color(),
            "colors": _fg_array(_fg_color()),
            "indices": _fg_indices(),
        },
    )
    text = _fg_object(
        "foxglove.TextPrimitive",
        {
            "pose": _fg_pose(),
            "billboard": boolean,
            "font_size": number,
            "scale_invariant": boolean,
            "color": _fg_color(),
            "text": string,
        },
    )
    model = _fg_object(
        "foxglove.ModelPrimitive",
        {
            "pose": _fg_pose(),
            "scale": _fg_xyz("foxglove.Vector3"),
            "color": _fg_color(),
            "override_color": boolean,
            "url": string,
            "media_type": string,
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    )
    key_value = _fg_object("foxglove.KeyValuePair", {"key": string, "value": string})
    entity = _fg_object(
        "foxglove.SceneEntity",
        {
            "timestamp": _fg_time(),
            "frame_id": string,
            "id": string,
            "lifetime": _fg_duration(),
            "frame_locked": boolean,
            "metadata": _fg_array(key_value),
            "arrows": _fg_array(arrow),
            "cubes": _fg_array(cube),
            "spheres": _fg_array(sphere),
            "cylinders": _fg_array(cylinder),
            "lines": _fg_array(line),
            "triangles": _fg_array(triangles),
            "texts": _fg_array(text),
            "models": _fg_array(model),
        },
    )
    deletion = _fg_object(
        "foxglove.SceneEntityDeletion",
        {
            "timestamp": _fg_time(),
            "type": _fg_enum("foxglove.SceneEntityDeletionType", ("MATCHING_ID", "ALL")),
            "id": string,
        },
    )
    schema = _fg_object(
        "foxglove.SceneUpdate",
        {"deletions": _fg_array(deletion), "entities": _fg_array(entity)},
    )
    schema["description"] = "An update to the entities displayed in a 3D scene"
    return schema


SCENE_SCHEMA: Final = _scene_update_schema()
SCENE_SCHEMA_NAME: Final = "foxglove.SceneUpdate"

CHANNEL_SCHEMAS: Final[Mapping[str, tuple[str, JsonDict]]] = MappingProxyType(
    {
        TOPIC_STATE: (STATE_SCHEMA["title"], STATE_SCHEMA),
        TOPIC_REFERENCE: (REFERENCE_SCHEMA["title"], REFERENCE_SCHEMA),
        TOPIC_OBSTACLES: (OBSTACLES_SCHEMA["title"], OBSTACLES_SCHEMA),
        TOPIC_GRAPH: (GRAPH_SCHEMA["title"], GRAPH_SCHEMA),
        TOPIC_STATS: (STATS_SCHEMA["title"], STATS_SCHEMA),
        TOPIC_SCENE: (SCENE_SCHEMA_NAME, SCENE_SCHEMA),
    }
)
"""Topic -> (schema name, jsonschema) of every channel a step writes."""


# --------------------------------------------------------------------------- payloads


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _vector(values: FloatArray) -> list[float | None]:
    return [_finite_or_none(v) for v in values.tolist()]


def _step_payloads(record: StepRecord) -> dict[str, JsonDict]:
    """JSON payloads of the five flock/control channels for one step (pure)."""
    k, t = int(record.k), float(record.t_s)
    stats = record.stats
    return {
        TOPIC_STATE: {
            "k": k,
            "t": t,
            "vehicles": [
                {
                    "id": i,
                    "position": _vector(record.position_m[i]),
                    "velocity": _vector(record.velocity_mps[i]),
                    "input": _vector(record.input_mps2[i]),
                    "fallback": bool(record.fallback_mask[i]),
                }
                for i in range(record.position_m.shape[0])
            ],
        },
        TOPIC_REFERENCE: {
            "k": k,
            "t": t,
            "position": _vector(record.reference.position_m),
            "velocity": _vector(record.reference.velocity_mps),
        },
        TOPIC_OBSTACLES: {
            "k": k,
            "t": t,
            "obstacles": [
                {
                    "id": o,
                    "position": _vector(obstacle.position_m),
                    "velocity": _vector(obstacle.velocity_mps),
                    "radius": float(obstacle.radius_m),
                }
                for o, obstacle in enumerate(record.obstacles)
            ],
        },
        TOPIC_GRAPH: {"k": k, "t": t, "edges": [[int(i), int(j)] for i, j in record.edges]},
        TOPIC_STATS: {
            "k": k,
            "t": t,
            "iterations": int(stats.iterations),
            "residual": _finite_or_none(stats.residual),
            "converged": bool(stats.converged),
            "compute_ms": _finite_or_none(stats.compute_ms),
            "solver_ms": _finite_or_none(stats.solver_ms),
            "fallbacks": int(stats.fallbacks),
            "infeasible": int(stats.infeasible),
            "filtered": int(stats.filtered),
            "kept": int(stats.kept),
            "relaxed": int(stats.relaxed),
            "separation_bound_m": _finite_or_none(stats.separation_bound_m),
        },
    }


_IDENTITY: Final = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_VEHICLE_RGBA: Final[Rgba] = (0.85, 0.15, 0.15, 0.9)
_FALLBACK_RGBA: Final[Rgba] = (1.0, 0.6, 0.0, 0.9)
_OBSTACLE_RGBA: Final[Rgba] = (0.15, 0.35, 0.9, 0.35)
_REFERENCE_RGBA: Final[Rgba] = (0.15, 0.35, 0.9, 1.0)
_LINK_RGBA: Final[Rgba] = (0.8, 0.8, 0.8, 1.0)
_TEXT_RGBA: Final[Rgba] = (1.0, 1.0, 1.0, 1.0)


def _rgba(color: Rgba) -> JsonDict:
    return dict(zip("rgba", color, strict=True))


def _xyz(position_m: FloatArray) -> JsonDict | None:
    """Foxglove point of a 2-D (z = 0) or 3-D position; None if not finite."""
    if not np.all(np.isfinite(position_m)):
        return None
    values = [float(v) for v in position_m]
    return dict(zip("xyz", [*values, 0.0][:3], strict=True))


def _sphere(center: JsonDict, diameter_m: float, color: Rgba) -> JsonDict:
    return {
        "pose": {"position": center, "orientation": dict(_IDENTITY)},
        "size": {"x": diameter_m, "y": diameter_m, "z": diameter_m},
        "color": _rgba(color),
    }


def _entity(entity_id: str, stamp: JsonDict, **primitives: list[JsonDict]) -> JsonDict:
    entity: JsonDict = {
        "timestamp": stamp,
        "frame_id": _WORLD_FRAME,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts"):
        entity[kind] = primitives.get(kind, [])
    entity["models"] = []
    return entity


def _scene_payload(record: StepRecord, *, stamp_ns: int, r_sep_m: float) -> JsonDict:
    """A ``foxglove.SceneUpdate`` of one step (pure).

    Vehicles are spheres of radius r_sep/2, so two spheres touch exactly when the
    separation constraint (6) is violated; obstacles are spheres of radius r_o, so a
    vehicle centre inside one violates (16). Entities keep fixed ids and every message
    restates all of them, so nothing stale is left in the scene.
    """
    stamp = {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}
    centers = [_xyz(q) for q in record.position_m]
    vehicle_spheres, labels = [], []
    for i, center in enumerate(centers):
        if center is None:
            continue
        color = _FALLBACK_RGBA if record.fallback_mask[i] else _VEHICLE_RGBA
        vehicle_spheres.append(_sphere(center, r_sep_m, color))
        label_at = dict(center, z=center["z"] + 0.6 * r_sep_m)
        labels.append(
            {
                "pose": {"position": label_at, "orientation": dict(_IDENTITY)},
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": _rgba(_TEXT_RGBA),
                "text": f"v{i}",
            }
        )
    link_points: list[JsonDict] = []
    for i, j in record.edges:
        a, b = centers[i], centers[j]
        if a is not None and b is not None:
            link_points += [a, b]
    links = {
        "type": 2,  # LINE_LIST: segments 0-1, 2-3, ...
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": dict(_IDENTITY)},
        "thickness": 2.0,
        "scale_invariant": True,
        "points": link_points,
        "color": _rgba(_LINK_RGBA),
        "colors": [],
        "indices": [],
    }
    obstacle_spheres = []
    for obstacle in record.obstacles:
        center = _xyz(obstacle.position_m)
        if center is not None:
            obstacle_spheres.append(_sphere(center, 2.0 * obstacle.radius_m, _OBSTACLE_RGBA))
    reference_center = _xyz(record.reference.position_m)
    reference_spheres = (
        []
        if reference_center is None
        else [_sphere(reference_center, 0.25 * r_sep_m, _REFERENCE_RGBA)]
    )
    return {
        "deletions": [],
        "entities": [
            _entity("vehicles", stamp, spheres=vehicle_spheres, texts=labels),
            _entity("proximity_links", stamp, lines=[links]),
            _entity("obstacles", stamp, spheres=obstacle_spheres),
            _entity("reference", stamp, spheres=reference_spheres),
        ],
    }


def _encode(payload: Mapping[str, Any]) -> bytes:
    return json.dumps(payload, allow_nan=False, separators=(",", ":")).encode("utf-8")


# --------------------------------------------------------------------------- metadata


def run_metadata(
    *,
    scenario: str,
    controller: str,
    flock: FlockParams,
    n: int,
    admm: AdmmParams | None = None,
    extra: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """Run metadata in the form :class:`FlightLogWriter` expects.

    Args:
        scenario: Scenario or mission name.
        controller: Controller name (e.g. ``"dmpc"``, ``"central"``, ``"olfati-saber"``).
        flock: Model, limits and radii of the run; stored whole as JSON and its radii
            and limits also as separate keys (in m, m/s, m/s², s).
        n: Number of vehicles.
        admm: ADMM settings, stored as JSON, if the controller uses ADMM.
        extra: Further string entries (must not clash with the keys above).

    Returns:
        A new ``dict`` of string keys to string values.
    """
    metadata = {
        "scenario": scenario,
        "controller": controller,
        "flock_params": json.dumps(asdict(flock), sort_keys=True),
        "r_sep_m": repr(float(flock.r_sep_m)),
        "r_comm_m": repr(float(flock.r_comm_m)),
        "r_obs_m": repr(float(flock.r_obs_m)),
        "max_speed_mps": repr(float(flock.max_speed_mps)),
        "max_accel_mps2": repr(float(flock.max_accel_mps2)),
        "sample_time_s": repr(float(flock.sample_time_s)),
        "n": str(int(n)),
        "dim": str(int(flock.dim)),
    }
    if admm is not None:
        metadata["admm_params"] = json.dumps(asdict(admm), sort_keys=True)
    for key, value in (extra or {}).items():
        if key in metadata:
            raise ValueError(f"extra metadata key {key!r} clashes with a standard key")
        metadata[key] = value
    return metadata


def _positive_float(path: Path, metadata: Mapping[str, str], key: str) -> float:
    try:
        value = float(metadata[key])
    except KeyError:
        raise LogFormatError(f"{path}: run metadata lacks {key!r}") from None
    except ValueError as e:
        raise LogFormatError(f"{path}: run metadata {key}={metadata[key]!r} is no number") from e
    if not (math.isfinite(value) and value > 0.0):
        raise LogFormatError(f"{path}: run metadata {key}={value} must be positive and finite")
    return value


def _optional_int(path: Path, metadata: Mapping[str, str], key: str) -> int | None:
    if key not in metadata:
        return None
    try:
        return int(metadata[key])
    except ValueError as e:
        raise LogFormatError(f"{path}: run metadata {key}={metadata[key]!r} is no integer") from e


# --------------------------------------------------------------------------- writer


class FlightLogWriter:
    """Writes one run into an MCAP file, one message per channel and step.

    Use it as a context manager: the file is finished (summary and indexes written)
    and closed when the block ends, also when it ends with an exception, so a run
    that fails still leaves a readable log.

    Not thread safe, like the ``mcap`` writer beneath it: one thread must own the
    writer and be the only one to call its methods; other threads post records to
    that thread (for instance through a queue).

    Args:
        path: File to create (overwritten if it exists).
        metadata: Run description written as the MCAP metadata record ``"run"``.
            Values are strings (parameters as JSON); the keys of
            :data:`REQUIRED_METADATA` must be present and hold positive numbers.
            If ``n`` and ``dim`` are given, every step must match them. Keys starting
            with ``log.`` are the writer's: it adds ``log.format_version``,
            ``log.start_time_ns`` and ``log.library_version``.
        start_time_ns: Wall-clock time of t = 0 in ns since the Unix epoch; defaults
            to the time of construction. Message times are this plus t_s.
        chunk_size: Bytes per MCAP chunk; smaller chunks reach the disk sooner.

    Raises:
        LogFormatError: Metadata that is not strings, lacks a required key, or uses a
            key reserved for the writer (prefix ``log.``); or the ``mcap`` library
            refused to start.
        OSError: The file cannot be created.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: Mapping[str, str],
        start_time_ns: int | None = None,
        chunk_size: int = 256 * 1024,
    ) -> None:
        self._path = Path(path)
        for key, value in metadata.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise LogFormatError(f"{self._path}: run metadata {key!r} is not str -> str")
            if key.startswith("log."):
                raise LogFormatError(f"{self._path}: run metadata key {key!r} is reserved")
        self._r_sep_m = _positive_float(self._path, metadata, "r_sep_m")
        for key in REQUIRED_METADATA:
            _positive_float(self._path, metadata, key)
        self._n = _optional_int(self._path, metadata, "n")
        self._dim = _optional_int(self._path, metadata, "dim")
        self._n_obstacles: int | None = None
        self._start_ns = time.time_ns() if start_time_ns is None else int(start_time_ns)
        self._last_t_s = -math.inf
        self._closed = False
        self._stream: IO[bytes] = open(self._path, "wb")  # noqa: SIM115 (closed in close())
        try:
            self._writer = Writer(self._stream, chunk_size=chunk_size)
            self._writer.start(profile="", library="groundstation")
            self._writer.add_metadata(
                METADATA_NAME,
                {
                    **metadata,
                    "log.format_version": FORMAT_VERSION,
                    "log.start_time_ns": str(self._start_ns),
                    "log.library_version": __version__,
                },
            )
            self._channels = {
                topic: self._register(topic, name, schema)
                for topic, (name, schema) in CHANNEL_SCHEMAS.items()
            }
        except McapError as e:
            self._stream.close()
            raise LogFormatError(f"{self._path}: cannot start MCAP file: {e}") from e
        self._event_schema_id: int | None = None
        self._event_channels: dict[str, int] = {}

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._path

    @property
    def start_time_ns(self) -> int:
        """Wall-clock time of t = 0 in ns since the Unix epoch."""
        return self._start_ns

    def _register(self, topic: str, schema_name: str, schema: JsonDict) -> int:
        schema_id = self._writer.register_schema(
            name=schema_name, encoding="jsonschema", data=_encode(schema)
        )
        return int(
            self._writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
        )

    def _log_time_ns(self, t_s: float) -> int:
        if not math.isfinite(t_s):
            raise LogFormatError(f"{self._path}: time t={t_s} s is not finite")
        log_time = self._start_ns + round(t_s * 1e9)
        if log_time < 0:
            raise LogFormatError(f"{self._path}: time t={t_s} s lies before the Unix epoch")
        return log_time

    def _check_open(self) -> None:
        if self._closed:
            raise LogFormatError(f"{self._path}: writer is closed")

    def _check_fits(self, record: StepRecord) -> None:
        n, dim = record.position_m.shape
        if n == 0:
            raise LogFormatError(f"{self._path}: step k={record.k} has no vehicles")
        if dim not in (2, 3):
            raise LogFormatError(f"{self._path}: step k={record.k} has dimension {dim}, not 2 or 3")
        if self._n is None:
            self._n = n
        if self._dim is None:
            self._dim = dim
        if (n, dim) != (self._n, self._dim):
            raise LogFormatError(
                f"{self._path}: step k={record.k} has n={n}, dim={dim}; "
                f"the log has n={self._n}, dim={self._dim}"
            )
        for name, array in (
            ("velocity_mps", record.velocity_mps),
            ("input_mps2", record.input_mps2),
        ):
            if array.shape != (n, dim):
                raise LogFormatError(f"{self._path}: step k={record.k}: {name} is {array.shape}")
        if record.fallback_mask.shape != (n,):
            raise LogFormatError(
                f"{self._path}: step k={record.k}: fallback_mask is {record.fallback_mask.shape}"
            )
        vectors = [record.reference.position_m, record.reference.velocity_mps]
        for obstacle in record.obstacles:
            vectors += [obstacle.position_m, obstacle.velocity_mps]
        if any(v.shape != (dim,) for v in vectors):
            raise LogFormatError(
                f"{self._path}: step k={record.k}: a reference or obstacle is not {dim}-D"
            )
        if self._n_obstacles is None:
            self._n_obstacles = len(record.obstacles)
        if len(record.obstacles) != self._n_obstacles:
            raise LogFormatError(
                f"{self._path}: step k={record.k} has {len(record.obstacles)} obstacles; "
                f"the log has {self._n_obstacles}"
            )
        if any(not 0 <= i < j < n for i, j in record.edges):
            raise LogFormatError(
                f"{self._path}: step k={record.k} has an edge that is not (i, j), 0 <= i < j < {n}"
            )
        if not record.t_s > self._last_t_s:
            raise LogFormatError(
                f"{self._path}: step k={record.k} at t={record.t_s} s does not follow "
                f"t={self._last_t_s} s"
            )

    def write_step(self, record: StepRecord) -> None:
        """Write one message on each step channel for sample k.

        Args:
            record: Everything measured and decided at sample k; t_s must increase
                from step to step, and n, dim and the number of obstacles stay fixed.

        Raises:
            LogFormatError: The writer is closed, the record does not fit the log, or
                the ``mcap`` library failed.
        """
        self._check_open()
        log_time = self._log_time_ns(record.t_s)
        self._check_fits(record)
        payloads = _step_payloads(record)
        payloads[TOPIC_SCENE] = _scene_payload(record, stamp_ns=log_time, r_sep_m=self._r_sep_m)
        encoded = {topic: _encode(payload) for topic, payload in payloads.items()}
        try:
            for topic, data in encoded.items():
                self._writer.add_message(
                    channel_id=self._channels[topic],
                    log_time=log_time,
                    publish_time=log_time,
                    data=data,
                    sequence=int(record.k) & 0xFFFFFFFF,
                )
        except McapError as e:
            raise LogFormatError(f"{self._path}: cannot write step k={record.k}: {e}") from e
        self._last_t_s = record.t_s

    def write_event(self, topic: str, payload: Mapping[str, Any], t_s: float) -> None:
        """Write a free-form JSON message (safety events, mode changes, ...).

        The channel is registered on first use with the schema ``{"type": "object"}``
        named ``groundstation.Event``.

        Args:
            topic: Channel name, e.g. ``"/safety/events"``; not one of the step topics.
            payload: JSON-serialisable mapping with string keys; written as is.
            t_s: Run time of the event in s (same clock as the steps).

        Raises:
            LogFormatError: The writer is closed, the topic is reserved or empty, the
                payload is not JSON, or the ``mcap`` library failed.
        """
        self._check_open()
        if not topic or topic in _RESERVED_TOPICS:
            raise LogFormatError(f"{self._path}: {topic!r} is not a free event topic")
        log_time = self._log_time_ns(t_s)
        try:
            data = _encode(payload)
        except (TypeError, ValueError) as e:
            raise LogFormatError(f"{self._path}: event on {topic} is not JSON: {e}") from e
        try:
            channel_id = self._event_channels.get(topic)
            if channel_id is None:
                if self._event_schema_id is None:
                    self._event_schema_id = int(
                        self._writer.register_schema(
                            name=EVENT_SCHEMA_NAME,
                            encoding="jsonschema",
                            data=_encode(EVENT_SCHEMA),
                        )
                    )
                channel_id = int(
                    self._writer.register_channel(
                        topic=topic, message_encoding="json", schema_id=self._event_schema_id
                    )
                )
                self._event_channels[topic] = channel_id
            self._writer.add_message(
                channel_id=channel_id, log_time=log_time, publish_time=log_time, data=data
            )
        except McapError as e:
            raise LogFormatError(f"{self._path}: cannot write event on {topic}: {e}") from e

    def flush(self) -> None:
        """Write the chunk in progress to the file (costs some compression).

        Raises:
            LogFormatError: The writer is closed or the ``mcap`` library failed.
        """
        self._check_open()
        try:
            self._writer.flush()
        except McapError as e:
            raise LogFormatError(f"{self._path}: cannot flush: {e}") from e

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes, footer) and close it; idempotent.

        Raises:
            LogFormatError: The ``mcap`` library failed to finish the file.
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        except McapError as e:
            raise LogFormatError(f"{self._path}: cannot finish MCAP file: {e}") from e
        finally:
            self._stream.close()

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


# --------------------------------------------------------------------------- reader


def _readonly(values: object, dtype: type) -> np.ndarray[Any, Any]:
    out: np.ndarray[Any, Any] = np.array(values, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, slots=True)
class FlightLog:
    """A run read back from a flight log, as read-only arrays over the K steps.

    Arrays are in the world frame (ENU), metres and seconds; a value that was not
    finite when logged reads back as NaN.

    Attributes:
        metadata: The run metadata record (string to string, read-only).
        k: (K,) sample indices.
        t_s: (K,) run times in s.
        position_m: (K, n, m) vehicle positions.
        velocity_mps: (K, n, m) vehicle velocities.
        input_mps2: (K, n, m) inputs applied from k to k+1.
        fallback_mask: (K, n) vehicles that applied a fallback input.
        reference_position_m: (K, m) reference positions q_r.
        reference_velocity_mps: (K, m) reference velocities p_r.
        obstacle_position_m: (K, n_o, m) obstacle positions.
        obstacle_velocity_mps: (K, n_o, m) obstacle velocities.
        obstacle_radius_m: (n_o,) required vehicle-obstacle distances r_o (first step).
        edges: Proximity-network edges (i, j) of every step.
        iterations: (K,) ADMM iterations per step.
        residual: (K,) final consensus residuals.
        converged: (K,) whether the stop criterion (12) was met.
        compute_ms: (K,) wall time of each control step in ms.
        solver_ms: (K,) time inside QP solvers in ms.
        fallbacks: (K,) vehicles on a fallback input.
        infeasible: (K,) infeasible or unsolved QPs.
        separation_bound_m: (K,) what the safety filter guaranteed between executed
            positions (inf without the filter, or in a log written before it).
        filter_kept: (K,) vehicles that flew their previous commitment.
        filter_changed: (K,) vehicles whose filter changed ADMM's first input.
    """

    metadata: Mapping[str, str]
    k: np.ndarray[Any, np.dtype[np.int64]]
    t_s: FloatArray
    position_m: FloatArray
    velocity_mps: FloatArray
    input_mps2: FloatArray
    fallback_mask: np.ndarray[Any, np.dtype[np.bool_]]
    reference_position_m: FloatArray
    reference_velocity_mps: FloatArray
    obstacle_position_m: FloatArray
    obstacle_velocity_mps: FloatArray
    obstacle_radius_m: FloatArray
    edges: tuple[tuple[tuple[int, int], ...], ...]
    iterations: np.ndarray[Any, np.dtype[np.int64]]
    residual: FloatArray
    converged: np.ndarray[Any, np.dtype[np.bool_]]
    compute_ms: FloatArray
    solver_ms: FloatArray
    fallbacks: np.ndarray[Any, np.dtype[np.int64]]
    infeasible: np.ndarray[Any, np.dtype[np.int64]]
    separation_bound_m: FloatArray
    filter_kept: np.ndarray[Any, np.dtype[np.int64]]
    filter_changed: np.ndarray[Any, np.dtype[np.int64]]

    @property
    def n_steps(self) -> int:
        """Number of logged steps K."""
        return int(self.t_s.shape[0])

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return int(self.position_m.shape[1])

    @property
    def dim(self) -> int:
        """Spatial dimension m."""
        return int(self.position_m.shape[2])

    @property
    def n_obstacles(self) -> int:
        """Number of obstacles n_o."""
        return int(self.obstacle_radius_m.shape[0])

    def metadata_float(self, key: str) -> float | None:
        """A run-metadata value as a float, or None if absent or not a number."""
        try:
            return float(self.metadata[key])
        except (KeyError, ValueError):
            return None


def flight_log_from_records(
    records: Sequence[StepRecord], metadata: Mapping[str, str] | None = None
) -> FlightLog:
    """Stack step records into a :class:`FlightLog` (no file involved).

    Args:
        records: At least one step; n, dim and the number of obstacles fixed.
        metadata: Run metadata to attach.

    Raises:
        ValueError: No records, or records whose shapes differ.
    """
    if not records:
        raise ValueError("a flight log needs at least one step")
    first = records[0]
    n, dim = first.position_m.shape
    n_obstacles = len(first.obstacles)
    for record in records:
        if record.position_m.shape != (n, dim) or len(record.obstacles) != n_obstacles:
            raise ValueError(f"step k={record.k} does not match the shape of step k={first.k}")

    def obstacle_array(attribute: str) -> FloatArray:
        values = [[getattr(o, attribute) for o in r.obstacles] for r in records]
        stacked = np.asarray(values, dtype=np.float64)
        return frozen_array(stacked.reshape(len(records), n_obstacles, dim))

    return FlightLog(
        metadata=MappingProxyType(dict(metadata or {})),
        k=_readonly([r.k for r in records], np.int64),
        t_s=frozen_array([r.t_s for r in records]),
        position_m=frozen_array([r.position_m for r in records]),
        velocity_mps=frozen_array([r.velocity_mps for r in records]),
        input_mps2=frozen_array([r.input_mps2 for r in records]),
        fallback_mask=_readonly([r.fallback_mask for r in records], np.bool_),
        reference_position_m=frozen_array([r.reference.position_m for r in records]),
        reference_velocity_mps=frozen_array([r.reference.velocity_mps for r in records]),
        obstacle_position_m=obstacle_array("position_m"),
        obstacle_velocity_mps=obstacle_array("velocity_mps"),
        obstacle_radius_m=frozen_array([o.radius_m for o in first.obstacles]),
        edges=tuple(tuple((int(i), int(j)) for i, j in r.edges) for r in records),
        iterations=_readonly([r.stats.iterations for r in records], np.int64),
        residual=frozen_array([r.stats.residual for r in records]),
        converged=_readonly([r.stats.converged for r in records], np.bool_),
        compute_ms=frozen_array([r.stats.compute_ms for r in records]),
        solver_ms=frozen_array([r.stats.solver_ms for r in records]),
        fallbacks=_readonly([r.stats.fallbacks for r in records], np.int64),
        infeasible=_readonly([r.stats.infeasible for r in records], np.int64),
        separation_bound_m=frozen_array([r.stats.separation_bound_m for r in records]),
        filter_kept=_readonly([r.stats.kept for r in records], np.int64),
        filter_changed=_readonly([r.stats.filtered - r.stats.kept for r in records], np.int64),
    )


def _nan_if_null(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _inf_if_null(value: float | None) -> float:
    return math.inf if value is None else float(value)


def _record_from_payloads(step: Mapping[str, JsonDict]) -> StepRecord:
    """Rebuild a StepRecord from the JSON payloads of one step (inverse of _step_payloads)."""
    state, stats = step[TOPIC_STATE], step[TOPIC_STATS]
    vehicles = sorted(state["vehicles"], key=lambda v: int(v["id"]))
    if [int(v["id"]) for v in vehicles] != list(range(len(vehicles))):
        raise ValueError("vehicle ids are not 0..n-1")
    reference = step[TOPIC_REFERENCE]
    obstacles = sorted(step[TOPIC_OBSTACLES]["obstacles"], key=lambda o: int(o["id"]))
    return StepRecord(
        k=int(state["k"]),
        t_s=float(state["t"]),
        position_m=np.array([v["position"] for v in vehicles], dtype=np.float64),
        velocity_mps=np.array([v["velocity"] for v in vehicles], dtype=np.float64),
        input_mps2=np.array([v["input"] for v in vehicles], dtype=np.float64),
        reference=Reference(
            np.array(reference["position"], dtype=np.float64),
            np.array(reference["velocity"], dtype=np.float64),
        ),
        obstacles=tuple(
            Obstacle(
                np.array(o["position"], dtype=np.float64),
                np.array(o["velocity"], dtype=np.float64),
                float(o["radius"]),
            )
            for o in obstacles
        ),
        edges=tuple((int(i), int(j)) for i, j in step[TOPIC_GRAPH]["edges"]),
        stats=ControlStats(
            iterations=int(stats["iterations"]),
            residual=_nan_if_null(stats["residual"]),
            converged=bool(stats["converged"]),
            compute_ms=_nan_if_null(stats["compute_ms"]),
            solver_ms=_nan_if_null(stats["solver_ms"]),
            fallbacks=int(stats["fallbacks"]),
            infeasible=int(stats["infeasible"]),
            filtered=int(stats.get("filtered", 0)),
            kept=int(stats.get("kept", 0)),
            relaxed=int(stats.get("relaxed", 0)),
            separation_bound_m=_inf_if_null(stats.get("separation_bound_m")),
        ),
        fallback_mask=np.array([bool(v["fallback"]) for v in vehicles], dtype=bool),
    )


# What a damaged or foreign file can make the mcap reader and our decoding raise.
_READ_ERRORS: Final = (
    McapError,
    struct.error,
    EOFError,
    ValueError,
    KeyError,
    TypeError,
    IndexError,
)


def _read_unfinished(
    stream: IO[bytes],
) -> tuple[dict[str, str], dict[str, dict[int, JsonDict]]]:
    """Metadata and step messages of an MCAP file without summary, up to where it ends."""
    metadata: dict[str, str] = {}
    by_topic: dict[str, dict[int, JsonDict]] = {topic: {} for topic in _STEP_TOPICS}
    topics: dict[int, str] = {}
    try:
        for record in StreamReader(stream, emit_chunks=False).records:
            if isinstance(record, McapChannel):
                topics[record.id] = record.topic
            elif isinstance(record, McapMetadata) and record.name == METADATA_NAME:
                metadata = dict(record.metadata)
            elif isinstance(record, McapMessage):
                topic = topics.get(record.channel_id)
                if topic in by_topic:
                    by_topic[topic][int(record.log_time)] = json.loads(record.data)
    except _READ_ERRORS:
        pass  # the file ends in the middle of a record: keep what came before
    return metadata, by_topic


def read_flight_log(path: str | Path) -> FlightLog:
    """Read a log written by :class:`FlightLogWriter` back into arrays.

    Steps are the messages on ``/flock/state`` in log-time order; the messages of the
    other step channels are matched to them by log time. ``/foxglove/scene`` and event
    channels are not read.

    Args:
        path: The MCAP file. A file that was never finished (the writer's process died)
            is read up to its last complete chunk.

    Returns:
        The run as a frozen :class:`FlightLog`.

    Raises:
        LogFormatError: The file is not MCAP, is damaged, has no ``/flock/state``
            messages, or a step lacks one of its channels. The message names the path.
        OSError: The file cannot be opened.
    """
    path = Path(path)
    metadata: dict[str, str] = {}
    by_topic: dict[str, dict[int, JsonDict]] = {topic: {} for topic in _STEP_TOPICS}
    recovered = False
    with open(path, "rb") as stream:
        try:
            reader = make_reader(stream)
            for record in reader.iter_metadata():
                if record.name == METADATA_NAME:
                    metadata = dict(record.metadata)
            for _schema, channel, message in reader.iter_messages(topics=list(_STEP_TOPICS)):
                by_topic[channel.topic][int(message.log_time)] = json.loads(message.data)
        except _READ_ERRORS as e:
            # No summary: a station that died before finishing the file. Read the
            # complete chunks front to back (what the 1 s flushes put on disk).
            stream.seek(0)
            metadata, by_topic = _read_unfinished(stream)
            recovered = True
            if not by_topic[TOPIC_STATE]:
                raise LogFormatError(f"{path}: not a readable MCAP flight log: {e}") from e
    if not by_topic[TOPIC_STATE]:
        raise LogFormatError(f"{path}: no messages on {TOPIC_STATE}; not a flight log")
    records = []
    for log_time in sorted(by_topic[TOPIC_STATE]):
        missing = [topic for topic in _STEP_TOPICS if log_time not in by_topic[topic]]
        if missing and recovered and log_time == max(by_topic[TOPIC_STATE]):
            break  # the last step of an unfinished file may be cut short
        if missing:
            raise LogFormatError(f"{path}: step at log time {log_time} ns lacks {missing}")
        try:
            records.append(_record_from_payloads({t: by_topic[t][log_time] for t in _STEP_TOPICS}))
        except _READ_ERRORS as e:
            raise LogFormatError(f"{path}: malformed step at log time {log_time} ns: {e}") from e
    try:
        return flight_log_from_records(records, metadata)
    except ValueError as e:
        raise LogFormatError(f"{path}: steps do not form one run: {e}") from e


# --------------------------------------------------------------------------- raw channels


class ChannelMessage(NamedTuple):
    """One message of any channel, decoded from JSON.

    Attributes:
        topic: The channel's topic, e.g. ``"/station/interlocks"``.
        log_time_ns: MCAP log time, ns since the Unix epoch (``start_time_ns + t_s``).
        payload: The decoded JSON object (read it, do not keep it across threads).
    """

    topic: str
    log_time_ns: int
    payload: Any


def iter_channel_messages(
    path: str | Path, topics: Iterable[str] | None = None
) -> Iterator[ChannelMessage]:
    """Every message of a log (or of some topics), decoded, in log-time order.

    Unlike :func:`read_flight_log` this reads any channel, the station's event
    channels (``/station/vehicles``, ``/station/interlocks``, ...) included, and
    checks nothing about the layout; a log without a given topic yields nothing for it.

    Args:
        path: The MCAP file.
        topics: Only these topics; every topic if None.

    Yields:
        One :class:`ChannelMessage` per message.

    Raises:
        LogFormatError: The file is not MCAP, is damaged, or a message is not JSON.
        OSError: The file cannot be opened.
    """
    path = Path(path)
    wanted = None if topics is None else list(topics)
    if wanted is not None and not wanted:
        return
    with open(path, "rb") as stream:
        try:
            reader = make_reader(stream)
            for _schema, channel, message in reader.iter_messages(
                topics=wanted, log_time_order=True
            ):
                if channel.message_encoding != "json":
                    raise LogFormatError(
                        f"{path}: channel {channel.topic} is {channel.message_encoding!r}, not json"
                    )
                payload = json.loads(message.data)
                yield ChannelMessage(channel.topic, int(message.log_time), payload)
        except (*_READ_ERRORS, OSError) as e:  # a short file fails its seek: OSError
            raise LogFormatError(f"{path}: not a readable MCAP log: {e}") from e


def read_run_metadata(path: str | Path) -> Mapping[str, str]:
    """The run metadata record of a log (read-only; empty if the log has none).

    Raises:
        LogFormatError: The file is not MCAP or is damaged.
        OSError: The file cannot be opened.
    """
    path = Path(path)
    metadata: dict[str, str] = {}
    with open(path, "rb") as stream:
        try:
            for record in make_reader(stream).iter_metadata():
                if record.name == METADATA_NAME:
                    metadata = dict(record.metadata)
        except (*_READ_ERRORS, OSError) as e:  # a short file fails its seek: OSError
            raise LogFormatError(f"{path}: not a readable MCAP log: {e}") from e
    return MappingProxyType(metadata)


__all__ += ["ChannelMessage", "iter_channel_messages", "read_run_metadata"]
