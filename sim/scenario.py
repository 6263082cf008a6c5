"""Simulation scenarios: a strict TOML loader into a frozen :class:`Scenario`.

A scenario file has these tables (every key is checked; an unknown key, a wrong type,
a vector of the wrong length, NaN/inf or an impossible value is a
:class:`~groundstation.errors.ConfigError` naming the file and the dotted key)::

    [scenario]            # name (str), steps (int >= 1), seed (int >= 0, default 0)
    [flock]               # any FlockParams field by name; missing ones take the defaults
    [admm]                # any AdmmParams field by name; missing ones take the defaults
    [reference]           # position_m, velocity_mps: vectors of length flock.dim
    [vehicles]            # positions_m = [[x, y], ...] (+ optional velocities_mps)
                          # or random = {count, center_m, spread_m}
    [[obstacles]]         # position_m, velocity_mps (default zeros),
                          # radius_m (default flock.r_obs_m); zero or more

``random`` draws positions uniformly in the axis-aligned box ``center_m ± spread_m``
with the scenario seed, rejecting a candidate closer than r_sep_m to a vehicle already
placed or closer than an obstacle's radius to its centre; random vehicles start at
rest. Built-in scenarios ship as TOML files in ``sim/scenarios``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.config import TomlParser as _Parser
from groundstation.config import kind_of as _kind
from groundstation.config import parse_admm_params, parse_flock_params, parse_toml
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.types import FlockState, Obstacle, Reference
from groundstation.errors import ConfigError

ARGUMENTS_SOURCE = "<arguments>"

# Rejection sampling of random vehicles: candidates drawn per vehicle, and full
# restarts after a dead end, before giving up with a ConfigError.
_CANDIDATES_PER_VEHICLE = 2000
_PLACEMENT_RESTARTS = 50

_TOP_LEVEL_KEYS = ("scenario", "flock", "admm", "reference", "vehicles", "obstacles")
_SCENARIO_KEYS = ("name", "steps", "seed")
_REFERENCE_KEYS = ("position_m", "velocity_mps")
_VEHICLES_KEYS = ("positions_m", "velocities_mps", "random")
_RANDOM_KEYS = ("count", "center_m", "spread_m")
_OBSTACLE_KEYS = ("position_m", "velocity_mps", "radius_m")


@dataclass(frozen=True, slots=True)
class Scenario:
    """A complete, validated simulation set-up.

    Attributes:
        name: Short name of the scenario.
        flock: Model, limits and radii.
        admm: Consensus-ADMM settings.
        initial_state: Vehicle positions (m) and velocities (m/s) at k = 0.
        reference: Reference x_r(0).
        obstacles: Obstacles at k = 0.
        steps: Number of samples to simulate.
        seed: Seed of the random placement (and of anything random in a run).
        source: Where the scenario came from: a file path, ``"<builtin:name>"``, ...

    Change a loaded scenario with :func:`with_overrides`, not ``dataclasses.replace``:
    the former re-validates and keeps the private source mapping in step.
    """

    name: str
    flock: FlockParams
    admm: AdmmParams
    initial_state: FlockState
    reference: Reference
    obstacles: tuple[Obstacle, ...]
    steps: int
    seed: int
    source: str = "<scenario>"
    # The validated mapping the scenario was built from, kept so that
    # :func:`with_overrides` can re-validate and re-sample; never handed out.
    _raw: Mapping[str, Any] | None = field(default=None, repr=False, compare=False)


# --------------------------------------------------------------------------- loading


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario TOML file.

    Args:
        path: The file to read.

    Returns:
        The scenario, with ``source`` set to ``str(path)``.

    Raises:
        ConfigError: Key ``"<file>"`` if the file cannot be read, ``"<toml>"`` if it is
            not valid TOML, otherwise the dotted key of the offending value.
    """
    source = str(path)
    try:
        raw_bytes = Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(source, "<file>", f"cannot read the file: {e.strerror or e}") from e
    return _load_bytes(raw_bytes, source)


def _load_bytes(raw_bytes: bytes, source: str) -> Scenario:
    return scenario_from_mapping(parse_toml(raw_bytes, source), source)


def builtin_scenarios() -> tuple[str, ...]:
    """Names of the scenarios shipped in ``sim/scenarios``, sorted."""
    folder = resources.files("sim").joinpath("scenarios")
    return tuple(
        sorted(
            entry.name.removesuffix(".toml")
            for entry in folder.iterdir()
            if entry.is_file() and entry.name.endswith(".toml")
        )
    )


def load_builtin(name: str) -> Scenario:
    """Load a built-in scenario by name (see :func:`builtin_scenarios`).

    Raises:
        ConfigError: Path ``"<builtin:name>"``, key ``"<file>"`` for an unknown name.
    """
    source = f"<builtin:{name}>"
    names = builtin_scenarios()
    if name not in names:
        raise ConfigError(
            source, "<file>", f"no built-in scenario {name!r}; choose one of {', '.join(names)}"
        )
    raw_bytes = resources.files("sim").joinpath("scenarios", f"{name}.toml").read_bytes()
    return _load_bytes(raw_bytes, source)


def resolve_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name, or a scenario file by path.

    A string that names a built-in scenario and contains no path separator and no
    ``.toml`` suffix is a built-in; anything else is read as a file.

    Raises:
        ConfigError: As :func:`load_scenario`; a missing file also lists the built-ins.
    """
    text = str(name_or_path)
    looks_like_path = (
        isinstance(name_or_path, Path) or text.endswith(".toml") or "/" in text or "\\" in text
    )
    names = builtin_scenarios()
    if not looks_like_path and text in names:
        return load_builtin(text)
    path = Path(text)
    if not path.is_file():
        raise ConfigError(
            text,
            "<file>",
            f"neither a scenario file nor a built-in scenario ({', '.join(names)})",
        )
    return load_scenario(path)


# --------------------------------------------------------------------------- overrides


def with_overrides(
    scenario: Scenario,
    *,
    steps: int | None = None,
    seed: int | None = None,
    epsilon: float | None = None,
    max_iterations: int | None = None,
    tightening: str | None = None,
    rho: float | None = None,
) -> Scenario:
    """A copy of ``scenario`` with some values replaced, validated like a file.

    The scenario is rebuilt from its mapping, so a new ``seed`` re-samples randomly
    placed vehicles and every cross-check (limits, spacing) runs again.

    Args:
        scenario: The scenario to start from.
        steps: New number of samples (``scenario.steps``).
        seed: New seed (``scenario.seed``).
        epsilon: New ADMM residual bound ε (``admm.epsilon``).
        max_iterations: New ADMM iteration cap (``admm.max_iterations``).
        tightening: ``"none"`` or ``"lemma1"`` (``admm.tightening``).
        rho: New ADMM penalty ρ of (10) (``admm.rho``).

    Returns:
        The new scenario; ``source`` is kept.

    Raises:
        ConfigError: Path ``"<arguments>"`` with the dotted key for a bad override.
    """
    raw: dict[str, Any] = (
        copy.deepcopy(dict(scenario._raw))
        if scenario._raw is not None
        else _mapping_from_scenario(scenario)
    )
    overridden: set[str] = set()
    for table, key, value in (
        ("scenario", "steps", steps),
        ("scenario", "seed", seed),
        ("admm", "epsilon", epsilon),
        ("admm", "max_iterations", max_iterations),
        ("admm", "tightening", tightening),
        ("admm", "rho", rho),
    ):
        if value is None:
            continue
        section = raw.get(table)
        if not isinstance(section, dict):
            section = {}
            raw[table] = section
        section[key] = value
        overridden.add(f"{table}.{key}")
    try:
        return scenario_from_mapping(raw, scenario.source)
    except ConfigError as e:
        if e.key in overridden:
            raise ConfigError(ARGUMENTS_SOURCE, e.key, e.reason) from e
        raise


def _mapping_from_scenario(scenario: Scenario) -> dict[str, Any]:
    """The mapping form (explicit positions) of a scenario built in code."""
    return {
        "scenario": {"name": scenario.name, "steps": scenario.steps, "seed": scenario.seed},
        "flock": dataclasses.asdict(scenario.flock),
        "admm": dataclasses.asdict(scenario.admm),
        "reference": {
            "position_m": scenario.reference.position_m.tolist(),
            "velocity_mps": scenario.reference.velocity_mps.tolist(),
        },
        "vehicles": {
            "positions_m": scenario.initial_state.position_m.tolist(),
            "velocities_mps": scenario.initial_state.velocity_mps.tolist(),
        },
        "obstacles": [
            {
                "position_m": o.position_m.tolist(),
                "velocity_mps": o.velocity_mps.tolist(),
                "radius_m": o.radius_m,
            }
            for o in scenario.obstacles
        ],
    }


# --------------------------------------------------------------------------- validation


def scenario_from_mapping(data: Mapping[str, Any], source: str) -> Scenario:
    """Validate a TOML-shaped mapping and build the scenario it describes.

    Used by the file loader, the built-ins and :func:`with_overrides`; see the module
    docstring for the layout.

    Args:
        data: The parsed TOML document (tables as dicts, arrays as lists).
        source: Where ``data`` came from, used as the path of any ConfigError.

    Returns:
        The scenario, with ``source`` set.

    Raises:
        ConfigError: For any unknown key, wrong type, wrong vector length, non-finite
            number or impossible value, naming the dotted key.
    """
    p = _Parser(source)
    root = p.table(data, "")
    p.no_unknown(root, _TOP_LEVEL_KEYS, "")

    scenario_table = p.table(p.required(root, "scenario", ""), "scenario")
    p.no_unknown(scenario_table, _SCENARIO_KEYS, "scenario")
    name = p.string(p.required(scenario_table, "name", "scenario"), "scenario.name")
    if not name.strip():
        raise ConfigError(source, "scenario.name", "must not be empty")
    steps = p.integer(p.required(scenario_table, "steps", "scenario"), "scenario.steps")
    if steps < 1:
        raise ConfigError(source, "scenario.steps", f"must be >= 1, got {steps}")
    seed = p.integer(scenario_table.get("seed", 0), "scenario.seed")
    if seed < 0:
        raise ConfigError(source, "scenario.seed", f"must be >= 0, got {seed}")

    flock = parse_flock_params(p, root.get("flock", {}))
    admm = parse_admm_params(p, root.get("admm", {}))
    dim = flock.dim

    reference_table = p.table(p.required(root, "reference", ""), "reference")
    p.no_unknown(reference_table, _REFERENCE_KEYS, "reference")
    reference = Reference(
        p.vector(
            p.required(reference_table, "position_m", "reference"), dim, "reference.position_m"
        ),
        p.vector(
            p.required(reference_table, "velocity_mps", "reference"), dim, "reference.velocity_mps"
        ),
    )
    reference_speed = float(np.linalg.norm(reference.velocity_mps))
    if reference_speed > flock.max_speed_mps:
        raise ConfigError(
            source,
            "reference.velocity_mps",
            f"speed {reference_speed:g} m/s exceeds flock.max_speed_mps = {flock.max_speed_mps:g}",
        )

    obstacles = _obstacles(p, root.get("obstacles", []), flock)
    state = _vehicles(p, p.required(root, "vehicles", ""), flock, obstacles, seed)

    return Scenario(
        name=name,
        flock=flock,
        admm=admm,
        initial_state=state,
        reference=reference,
        obstacles=obstacles,
        steps=steps,
        seed=seed,
        source=source,
        _raw=copy.deepcopy(dict(data)),
    )


def _obstacles(p: _Parser, raw: object, flock: FlockParams) -> tuple[Obstacle, ...]:
    if not isinstance(raw, list):
        raise ConfigError(
            p.source, "obstacles", f"must be an array of tables ([[obstacles]]), got {_kind(raw)}"
        )
    out: list[Obstacle] = []
    for index, item in enumerate(raw):
        prefix = f"obstacles[{index}]"
        table = p.table(item, prefix)
        p.no_unknown(table, _OBSTACLE_KEYS, prefix)
        position = p.vector(
            p.required(table, "position_m", prefix), flock.dim, f"{prefix}.position_m"
        )
        velocity = p.vector(
            table.get("velocity_mps", [0.0] * flock.dim), flock.dim, f"{prefix}.velocity_mps"
        )
        radius = p.number(table.get("radius_m", flock.r_obs_m), f"{prefix}.radius_m")
        if radius <= 0.0:
            raise ConfigError(p.source, f"{prefix}.radius_m", f"must be > 0, got {radius:g}")
        out.append(Obstacle(position, velocity, radius))
    return tuple(out)


def _vehicles(
    p: _Parser, raw: object, flock: FlockParams, obstacles: tuple[Obstacle, ...], seed: int
) -> FlockState:
    table = p.table(raw, "vehicles")
    p.no_unknown(table, _VEHICLES_KEYS, "vehicles")
    has_positions = "positions_m" in table
    has_random = "random" in table
    if has_positions == has_random:
        raise ConfigError(
            p.source, "vehicles", "give exactly one of positions_m = [[...], ...] or random = {...}"
        )
    if has_random:
        if "velocities_mps" in table:
            raise ConfigError(
                p.source, "vehicles.velocities_mps", "only allowed together with positions_m"
            )
        position = _random_positions(p, table["random"], flock, obstacles, seed)
        return FlockState(position, np.zeros_like(position))

    position = p.matrix(table["positions_m"], flock.dim, "vehicles.positions_m")
    n = position.shape[0]
    if "velocities_mps" in table:
        velocity = p.matrix(table["velocities_mps"], flock.dim, "vehicles.velocities_mps")
        if velocity.shape[0] != n:
            raise ConfigError(
                p.source,
                "vehicles.velocities_mps",
                f"has {velocity.shape[0]} rows but positions_m has {n}",
            )
    else:
        velocity = np.zeros_like(position)

    diff = position[:, None, :] - position[None, :, :]
    distance = np.sqrt(np.sum(diff * diff, axis=-1))
    rows, cols = np.nonzero(np.triu(distance < flock.r_sep_m, k=1))
    if rows.size:
        i, j = int(rows[0]), int(cols[0])
        raise ConfigError(
            p.source,
            "vehicles.positions_m",
            f"vehicles {i} and {j} are {distance[i, j]:.4g} m apart, closer than "
            f"flock.r_sep_m = {flock.r_sep_m:g}",
        )
    for o_index, obstacle in enumerate(obstacles):
        gap = np.linalg.norm(position - obstacle.position_m, axis=1)
        inside = np.nonzero(gap < obstacle.radius_m)[0]
        if inside.size:
            i = int(inside[0])
            raise ConfigError(
                p.source,
                f"vehicles.positions_m[{i}]",
                f"vehicle {i} is {gap[i]:.4g} m from obstacles[{o_index}], closer than its "
                f"radius {obstacle.radius_m:g}",
            )
    speed = np.linalg.norm(velocity, axis=1)
    too_fast = np.nonzero(speed > flock.max_speed_mps)[0]
    if too_fast.size:
        i = int(too_fast[0])
        raise ConfigError(
            p.source,
            f"vehicles.velocities_mps[{i}]",
            f"speed {speed[i]:.4g} m/s exceeds flock.max_speed_mps = {flock.max_speed_mps:g}",
        )
    return FlockState(position, velocity)


def _random_positions(
    p: _Parser, raw: object, flock: FlockParams, obstacles: tuple[Obstacle, ...], seed: int
) -> np.ndarray:
    """Rejection-sample ``count`` positions pairwise >= r_sep_m apart, clear of obstacles."""
    table = p.table(raw, "vehicles.random")
    p.no_unknown(table, _RANDOM_KEYS, "vehicles.random")
    count = p.integer(p.required(table, "count", "vehicles.random"), "vehicles.random.count")
    if count < 1:
        raise ConfigError(p.source, "vehicles.random.count", f"must be >= 1, got {count}")
    center = p.vector(
        p.required(table, "center_m", "vehicles.random"), flock.dim, "vehicles.random.center_m"
    )
    spread = p.number(p.required(table, "spread_m", "vehicles.random"), "vehicles.random.spread_m")
    if spread <= 0.0:
        raise ConfigError(p.source, "vehicles.random.spread_m", f"must be > 0, got {spread:g}")

    rng = np.random.default_rng(seed)
    low, high = center - spread, center + spread
    if obstacles:
        obstacle_centres = np.stack([o.position_m for o in obstacles])
        obstacle_radii = np.array([o.radius_m for o in obstacles])
    for _ in range(_PLACEMENT_RESTARTS):
        placed = np.zeros((0, flock.dim))
        for _vehicle in range(count):
            candidates = rng.uniform(low, high, size=(_CANDIDATES_PER_VEHICLE, flock.dim))
            ok = np.ones(_CANDIDATES_PER_VEHICLE, dtype=bool)
            if placed.shape[0]:
                gap = np.linalg.norm(candidates[:, None, :] - placed[None, :, :], axis=-1)
                ok &= np.all(gap >= flock.r_sep_m, axis=1)
            if obstacles:
                gap_o = np.linalg.norm(
                    candidates[:, None, :] - obstacle_centres[None, :, :], axis=-1
                )
                ok &= np.all(gap_o >= obstacle_radii[None, :], axis=1)
            hits = np.flatnonzero(ok)
            if hits.size == 0:
                break
            placed = np.vstack([placed, candidates[hits[0]]])
        if placed.shape[0] == count:
            return placed
    raise ConfigError(
        p.source,
        "vehicles.random",
        f"could not place {count} vehicles at least flock.r_sep_m = {flock.r_sep_m:g} m "
        f"apart (and clear of obstacles) within center_m ± {spread:g} m after "
        f"{_PLACEMENT_RESTARTS} attempts; increase spread_m or lower count",
    )


# --------------------------------------------------------------------------- primitives
