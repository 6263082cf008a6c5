"""Scenario loading: built-ins, random placement, and refusal of every bad input."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.control.metrics import min_pairwise_distance
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.errors import ConfigError
from sim.scenario import (
    Scenario,
    builtin_scenarios,
    load_builtin,
    load_scenario,
    resolve_scenario,
    scenario_from_mapping,
    with_overrides,
)

# ----------------------------------------------------------------------------- helpers


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(type(value))


def to_toml(data: dict[str, Any]) -> str:
    """Minimal TOML writer for scenario-shaped mappings (tables, [[obstacles]])."""
    lines: list[str] = []
    for key, value in data.items():
        if not isinstance(value, dict) and not (
            isinstance(value, list) and value and all(isinstance(v, dict) for v in value)
        ):
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in data.items():
        if isinstance(value, dict):
            lines.append(f"\n[{key}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in value.items())
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for item in value:
                lines.append(f"\n[[{key}]]")
                lines.extend(f"{k} = {_toml_value(v)}" for k, v in item.items())
    return "\n".join(lines) + "\n"


def base() -> dict[str, Any]:
    """A small valid scenario: three vehicles in a row, one obstacle."""
    return {
        "scenario": {"name": "unit", "steps": 20, "seed": 3},
        "flock": {"dim": 2, "r_sep_m": 1.0, "r_comm_m": 1.5, "r_obs_m": 0.5},
        "admm": {"epsilon": 0.05},
        "reference": {"position_m": [0.0, 0.0], "velocity_mps": [1.0, 0.0]},
        "vehicles": {
            "positions_m": [[0.0, 0.0], [1.2, 0.0], [2.4, 0.0]],
            "velocities_mps": [[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]],
        },
        "obstacles": [{"position_m": [10.0, 0.0], "velocity_mps": [-0.5, 0.0], "radius_m": 0.8}],
    }


def random_base() -> dict[str, Any]:
    data = base()
    data["vehicles"] = {"random": {"count": 6, "center_m": [0.0, 0.0], "spread_m": 3.0}}
    return data


def load_written(tmp_path: Path, data: dict[str, Any]) -> tuple[Path, Scenario]:
    path = tmp_path / "scenario.toml"
    path.write_text(to_toml(data), encoding="utf-8")
    return path, load_scenario(path)


def refused(tmp_path: Path, data: dict[str, Any]) -> tuple[Path, ConfigError]:
    path = tmp_path / "bad.toml"
    path.write_text(to_toml(data), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    return path, info.value


def pairwise_ok(position: np.ndarray, r_sep: float) -> bool:
    return min_pairwise_distance(position) >= r_sep


# ----------------------------------------------------------------------------- built-ins


def test_builtin_names() -> None:
    assert builtin_scenarios() == ("experiment", "paper", "paper-3d")


@pytest.mark.parametrize("name", builtin_scenarios())
def test_builtin_loads_and_is_consistent(name: str) -> None:
    s = load_builtin(name)
    assert s.name == name
    assert s.source == f"<builtin:{name}>"
    assert s.initial_state.dim == s.flock.dim
    assert s.reference.position_m.shape == (s.flock.dim,)
    assert pairwise_ok(s.initial_state.position_m, s.flock.r_sep_m)
    assert np.all(s.initial_state.velocity_mps == 0.0)
    for o in s.obstacles:
        gap = np.linalg.norm(s.initial_state.position_m - o.position_m, axis=1)
        assert np.all(gap >= o.radius_m)
    assert resolve_scenario(name).initial_state.position_m.tolist() == (
        s.initial_state.position_m.tolist()
    )


def test_paper_values() -> None:
    s = load_builtin("paper")
    f = s.flock
    assert (f.dim, f.sample_time_s, f.horizon) == (2, 0.1, 15)
    assert (f.max_speed_mps, f.max_accel_mps2) == (3.0, 2.0)
    assert (f.r_sep_m, f.r_obs_m, f.r_comm_m) == (5.0, 5.0, 7.0)
    # The paper's cap; ρ and ε as tuned with the safety filter (docs/paper-notes.md).
    assert (s.admm.epsilon, s.admm.max_iterations, s.admm.rho) == (0.5, 10, 70.0)
    assert s.initial_state.n == 10 and s.steps == 300
    assert s.reference.stacked().tolist() == [0.0, 0.0, 1.0, 1.0]
    assert len(s.obstacles) == 1
    assert s.obstacles[0].position_m.tolist() == [40.0, 40.0]
    assert s.obstacles[0].velocity_mps.tolist() == [0.0, 0.0]
    assert s.obstacles[0].radius_m == 5.0
    assert np.all(np.abs(s.initial_state.position_m) <= 10.0)


def test_experiment_values() -> None:
    s = load_builtin("experiment")
    f = s.flock
    assert (f.max_speed_mps, f.max_accel_mps2) == (0.3, 0.2)
    assert (f.r_sep_m, f.r_obs_m, f.r_comm_m) == (0.25, 0.25, 0.35)
    assert s.initial_state.n == 4
    q = s.initial_state.position_m
    assert np.all((q >= 1.5) & (q <= 2.0))  # the paper's {x, y ∈ [1.5, 2]}
    assert s.reference.stacked().tolist() == [2.0, 2.0, 0.1, 0.1]
    (o,) = s.obstacles
    assert o.position_m.tolist() == [4.5, 4.5]
    assert o.velocity_mps.tolist() == [-0.1, -0.1]
    assert o.radius_m == 0.25


def test_paper_3d_obstacle_on_reference_path() -> None:
    s = load_builtin("paper-3d")
    assert s.flock.dim == 3 and s.initial_state.n == 10
    (o,) = s.obstacles
    # Some time within the run puts the reference inside the obstacle.
    times = np.arange(s.steps) * s.flock.sample_time_s
    path = s.reference.position_m + times[:, None] * s.reference.velocity_mps
    assert np.min(np.linalg.norm(path - o.position_m, axis=1)) < o.radius_m


def test_unknown_builtin_and_missing_path() -> None:
    with pytest.raises(ConfigError) as info:
        load_builtin("nope")
    assert (info.value.path, info.value.key) == ("<builtin:nope>", "<file>")
    with pytest.raises(ConfigError) as info:
        resolve_scenario("nope")
    assert (info.value.path, info.value.key) == ("nope", "<file>")
    assert "paper" in info.value.reason


def test_resolve_accepts_a_path(tmp_path: Path) -> None:
    path, _ = load_written(tmp_path, base())
    assert resolve_scenario(str(path)).source == str(path)
    assert resolve_scenario(path).name == "unit"


# ----------------------------------------------------------------------------- good files


def test_valid_file_round_trip(tmp_path: Path) -> None:
    path, s = load_written(tmp_path, base())
    assert s.source == str(path)
    assert s.name == "unit" and s.steps == 20 and s.seed == 3
    # Missing keys take the dataclass defaults; ints are accepted for floats.
    assert s.flock == FlockParams(r_sep_m=1.0, r_comm_m=1.5, r_obs_m=0.5)
    assert isinstance(s.flock.r_sep_m, float)
    assert s.admm == AdmmParams(epsilon=0.05)
    assert s.initial_state.velocity_mps[1].tolist() == [0.5, 0.0]
    assert s.obstacles[0].radius_m == 0.8
    assert not s.initial_state.position_m.flags.writeable


def test_defaults_for_optional_keys(tmp_path: Path) -> None:
    data = base()
    del data["flock"]["r_obs_m"]
    del data["admm"]
    del data["scenario"]["seed"]
    del data["vehicles"]["velocities_mps"]
    data["obstacles"] = [{"position_m": [10, 0]}]
    data["flock"]["r_comm_m"] = 2  # int where a float is expected
    _, s = load_written(tmp_path, data)
    assert s.admm == AdmmParams()
    assert s.seed == 0
    assert s.flock.r_comm_m == 2.0
    assert np.all(s.initial_state.velocity_mps == 0.0)
    assert s.obstacles[0].radius_m == FlockParams().r_obs_m
    assert s.obstacles[0].velocity_mps.tolist() == [0.0, 0.0]


def test_no_obstacles_is_fine(tmp_path: Path) -> None:
    data = base()
    del data["obstacles"]
    _, s = load_written(tmp_path, data)
    assert s.obstacles == ()


# ----------------------------------------------------------------------------- random


def test_random_placement_respects_spacing_and_is_reproducible(tmp_path: Path) -> None:
    data = random_base()
    _, a = load_written(tmp_path, data)
    _, b = load_written(tmp_path, data)
    assert a.initial_state.n == 6
    assert pairwise_ok(a.initial_state.position_m, a.flock.r_sep_m)
    assert np.array_equal(a.initial_state.position_m, b.initial_state.position_m)
    assert np.all(np.abs(a.initial_state.position_m) <= 3.0)
    data["scenario"]["seed"] = 4
    _, c = load_written(tmp_path, data)
    assert not np.array_equal(a.initial_state.position_m, c.initial_state.position_m)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(min_value=0, max_value=2**32), dim=st.sampled_from([2, 3]))
def test_random_placement_property(seed: int, dim: int) -> None:
    data = random_base()
    data["scenario"]["seed"] = seed
    data["flock"]["dim"] = dim
    data["reference"] = {"position_m": [0.0] * dim, "velocity_mps": [0.0] * dim}
    data["vehicles"]["random"]["center_m"] = [1.0] * dim
    data["obstacles"] = [{"position_m": [1.0] * dim, "radius_m": 1.0}]
    s = scenario_from_mapping(data, "<test>")
    q = s.initial_state.position_m
    assert q.shape == (6, dim)
    assert pairwise_ok(q, s.flock.r_sep_m)
    assert np.all(np.linalg.norm(q - 1.0, axis=1) >= 1.0)  # clear of the obstacle
    again = scenario_from_mapping(data, "<test>")
    assert np.array_equal(q, again.initial_state.position_m)


def test_impossible_random_placement_is_refused(tmp_path: Path) -> None:
    data = random_base()
    data["vehicles"]["random"] = {"count": 30, "center_m": [0, 0], "spread_m": 1.0}
    path, err = refused(tmp_path, data)
    assert (err.path, err.key) == (str(path), "vehicles.random")


# ----------------------------------------------------------------------------- overrides


def test_overrides_revalidate_and_resample() -> None:
    s = scenario_from_mapping(random_base(), "<test>")
    same = with_overrides(s, steps=5, epsilon=0.5, max_iterations=3, tightening="lemma1", rho=100.0)
    assert (same.steps, same.admm.epsilon, same.admm.max_iterations) == (5, 0.5, 3)
    assert same.admm.rho == 100.0
    assert same.admm.tightening == "lemma1"
    assert same.source == "<test>"
    assert np.array_equal(same.initial_state.position_m, s.initial_state.position_m)
    other = with_overrides(s, seed=s.seed + 1)
    assert not np.array_equal(other.initial_state.position_m, s.initial_state.position_m)
    assert pairwise_ok(other.initial_state.position_m, s.flock.r_sep_m)
    back = with_overrides(other, seed=s.seed)
    assert np.array_equal(back.initial_state.position_m, s.initial_state.position_m)


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"steps": 0}, "scenario.steps"),
        ({"steps": True}, "scenario.steps"),
        ({"seed": -1}, "scenario.seed"),
        ({"epsilon": 0.0}, "admm.epsilon"),
        ({"epsilon": math.nan}, "admm.epsilon"),
        ({"max_iterations": 0}, "admm.max_iterations"),
        ({"tightening": "lemma2"}, "admm.tightening"),
        ({"rho": 0.0}, "admm.rho"),
        ({"rho": math.inf}, "admm.rho"),
    ],
)
def test_bad_overrides_name_the_arguments(kwargs: dict[str, Any], key: str) -> None:
    s = load_builtin("paper")
    with pytest.raises(ConfigError) as info:
        with_overrides(s, **kwargs)
    assert (info.value.path, info.value.key) == ("<arguments>", key)


def test_overrides_of_a_scenario_built_in_code() -> None:
    s = load_builtin("experiment")
    bare = Scenario(
        name=s.name,
        flock=s.flock,
        admm=s.admm,
        initial_state=s.initial_state,
        reference=s.reference,
        obstacles=s.obstacles,
        steps=s.steps,
        seed=s.seed,
    )
    o = with_overrides(bare, steps=7, seed=99)
    assert o.steps == 7 and o.seed == 99
    # Explicit positions: a new seed changes nothing.
    assert np.array_equal(o.initial_state.position_m, s.initial_state.position_m)


# ----------------------------------------------------------------------------- refusals


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """Mutation setting a dotted path ("flock.dim", "obstacles.0.radius_m")."""

    def apply(data: dict[str, Any]) -> None:
        parts = path.split(".")
        node: Any = data
        for part in parts[:-1]:
            node = node[int(part)] if isinstance(node, list) else node[part]
        last = parts[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value

    return apply


def _delete(path: str) -> Callable[[dict[str, Any]], None]:
    """Mutation deleting a dotted path."""

    def apply(data: dict[str, Any]) -> None:
        parts = path.split(".")
        node: Any = data
        for part in parts[:-1]:
            node = node[int(part)] if isinstance(node, list) else node[part]
        del node[parts[-1]]

    return apply


def _random_vehicles(data: dict[str, Any]) -> None:
    data["vehicles"]["random"] = {"count": 3, "center_m": [0, 0], "spread_m": 5.0}


BAD_CASES: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
    # unknown keys, at every level
    ("unknown top-level", _set("extra", 1), "extra"),
    ("unknown scenario key", _set("scenario.title", "x"), "scenario.title"),
    ("unknown flock key", _set("flock.r_com_m", 7.0), "flock.r_com_m"),
    ("unknown admm key", _set("admm.iterations", 3), "admm.iterations"),
    (
        "unknown reference key",
        _set("reference.acceleration_mps2", [0, 0]),
        "reference.acceleration_mps2",
    ),
    ("unknown vehicles key", _set("vehicles.count", 3), "vehicles.count"),
    ("unknown obstacle key", _set("obstacles.0.shape", "disc"), "obstacles[0].shape"),
    # missing required tables and keys
    ("missing scenario", _delete("scenario"), "scenario"),
    ("missing name", _delete("scenario.name"), "scenario.name"),
    ("missing steps", _delete("scenario.steps"), "scenario.steps"),
    ("missing reference", _delete("reference"), "reference"),
    ("missing reference velocity", _delete("reference.velocity_mps"), "reference.velocity_mps"),
    ("missing vehicles", _delete("vehicles"), "vehicles"),
    ("missing obstacle position", _delete("obstacles.0.position_m"), "obstacles[0].position_m"),
    # wrong types
    ("table as a value", _set("flock", 3), "flock"),
    ("name not a string", _set("scenario.name", 5), "scenario.name"),
    ("empty name", _set("scenario.name", " "), "scenario.name"),
    ("bool is not an int", _set("flock.horizon", True), "flock.horizon"),
    ("float is not an int", _set("flock.horizon", 15.0), "flock.horizon"),
    ("bool is not a float", _set("flock.max_speed_mps", True), "flock.max_speed_mps"),
    ("string is not a float", _set("flock.r_sep_m", "1.0"), "flock.r_sep_m"),
    ("bool steps", _set("scenario.steps", False), "scenario.steps"),
    ("float seed", _set("scenario.seed", 1.5), "scenario.seed"),
    ("tightening not a string", _set("admm.tightening", 1), "admm.tightening"),
    ("unknown stop rule", _set("admm.stop", "everywhere"), "admm.stop"),
    ("stop rule not a string", _set("admm.stop", True), "admm.stop"),
    ("vector not an array", _set("reference.position_m", 0.0), "reference.position_m"),
    ("vector of strings", _set("reference.position_m", ["0", "0"]), "reference.position_m"),
    ("obstacles not an array", _set("obstacles", {"position_m": [0, 0]}), "obstacles"),
    # wrong vector lengths (must equal flock.dim)
    ("reference length", _set("reference.position_m", [0.0, 0.0, 0.0]), "reference.position_m"),
    ("reference velocity length", _set("reference.velocity_mps", [1.0]), "reference.velocity_mps"),
    (
        "vehicle row length",
        _set("vehicles.positions_m.2", [2.4, 0.0, 1.0]),
        "vehicles.positions_m[2]",
    ),
    ("velocity row length", _set("vehicles.velocities_mps.1", [0.5]), "vehicles.velocities_mps[1]"),
    ("obstacle length", _set("obstacles.0.position_m", [10.0]), "obstacles[0].position_m"),
    (
        "obstacle velocity length",
        _set("obstacles.0.velocity_mps", [0, 0, 0]),
        "obstacles[0].velocity_mps",
    ),
    ("3-D flock, 2-D vectors", _set("flock.dim", 3), "reference.position_m"),
    (
        "velocity rows count",
        _set("vehicles.velocities_mps", [[0.0, 0.0]]),
        "vehicles.velocities_mps",
    ),
    ("no vehicles", _set("vehicles.positions_m", []), "vehicles.positions_m"),
    # NaN / inf
    ("nan radius", _set("flock.r_comm_m", math.nan), "flock.r_comm_m"),
    ("inf time", _set("flock.sample_time_s", math.inf), "flock.sample_time_s"),
    ("inf reference", _set("reference.velocity_mps", [math.inf, 0.0]), "reference.velocity_mps"),
    ("nan vehicle", _set("vehicles.positions_m.1", [math.nan, 0.0]), "vehicles.positions_m[1]"),
    ("nan obstacle radius", _set("obstacles.0.radius_m", math.nan), "obstacles[0].radius_m"),
    ("-inf epsilon", _set("admm.epsilon", -math.inf), "admm.epsilon"),
    # impossible values
    ("zero sample time", _set("flock.sample_time_s", 0.0), "flock.sample_time_s"),
    ("negative sample time", _set("flock.sample_time_s", -0.1), "flock.sample_time_s"),
    ("horizon 1", _set("flock.horizon", 1), "flock.horizon"),
    ("dim 1", _set("flock.dim", 1), "flock.dim"),
    ("dim 4", _set("flock.dim", 4), "flock.dim"),
    ("zero speed", _set("flock.max_speed_mps", 0.0), "flock.max_speed_mps"),
    ("negative accel", _set("flock.max_accel_mps2", -2.0), "flock.max_accel_mps2"),
    ("zero r_sep", _set("flock.r_sep_m", 0.0), "flock.r_sep_m"),
    ("negative r_obs", _set("flock.r_obs_m", -1.0), "flock.r_obs_m"),
    ("r_comm == r_sep", _set("flock.r_comm_m", 1.0), "flock.r_comm_m"),
    ("r_comm < r_sep", _set("flock.r_comm_m", 0.5), "flock.r_comm_m"),
    ("negative weight", _set("flock.q_velocity", -1.0), "flock.q_velocity"),
    ("zero input weight", _set("flock.r_input", 0.0), "flock.r_input"),
    ("polygon 3", _set("flock.polygon_sides", 3), "flock.polygon_sides"),
    ("rho 0", _set("admm.rho", 0.0), "admm.rho"),
    ("max_iterations 0", _set("admm.max_iterations", 0), "admm.max_iterations"),
    ("epsilon 0", _set("admm.epsilon", 0.0), "admm.epsilon"),
    ("epsilon negative", _set("admm.epsilon", -0.1), "admm.epsilon"),
    ("tightening unknown", _set("admm.tightening", "lemma2"), "admm.tightening"),
    ("steps 0", _set("scenario.steps", 0), "scenario.steps"),
    ("negative seed", _set("scenario.seed", -1), "scenario.seed"),
    ("zero obstacle radius", _set("obstacles.0.radius_m", 0.0), "obstacles[0].radius_m"),
    ("reference too fast", _set("reference.velocity_mps", [3.0, 0.1]), "reference.velocity_mps"),
    ("vehicles too close", _set("vehicles.positions_m.2", [0.5, 0.5]), "vehicles.positions_m"),
    ("too fast", _set("vehicles.velocities_mps.2", [3.0, 0.1]), "vehicles.velocities_mps[2]"),
    ("vehicle in obstacle", _set("obstacles.0.position_m", [2.4, 0.5]), "vehicles.positions_m[2]"),
    # vehicles: exactly one of positions_m / random
    ("both positions and random", _random_vehicles, "vehicles"),
    ("neither", _set("vehicles", {}), "vehicles"),
]


@pytest.mark.parametrize(
    ("mutate", "key"), [(m, k) for _, m, k in BAD_CASES], ids=[c[0] for c in BAD_CASES]
)
def test_bad_input_is_refused_with_path_and_key(
    tmp_path: Path, mutate: Callable[[dict[str, Any]], None], key: str
) -> None:
    data = base()
    mutate(data)
    path, err = refused(tmp_path, data)
    assert err.path == str(path)
    assert err.key == key, err.reason
    assert str(path) in str(err) and key in str(err)


def test_close_pair_names_both_indices(tmp_path: Path) -> None:
    data = base()
    data["vehicles"]["positions_m"][2] = [0.5, 0.5]
    _, err = refused(tmp_path, data)
    assert "vehicles 0 and 2" in err.reason


BAD_RANDOM: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
    ("unknown random key", _set("vehicles.random.shape", "disc"), "vehicles.random.shape"),
    ("missing count", _delete("vehicles.random.count"), "vehicles.random.count"),
    ("zero count", _set("vehicles.random.count", 0), "vehicles.random.count"),
    ("bool count", _set("vehicles.random.count", True), "vehicles.random.count"),
    ("center length", _set("vehicles.random.center_m", [0.0]), "vehicles.random.center_m"),
    ("zero spread", _set("vehicles.random.spread_m", 0.0), "vehicles.random.spread_m"),
    ("nan spread", _set("vehicles.random.spread_m", math.nan), "vehicles.random.spread_m"),
    ("random not a table", _set("vehicles.random", 6), "vehicles.random"),
    (
        "velocities with random",
        _set("vehicles.velocities_mps", [[0, 0]]),
        "vehicles.velocities_mps",
    ),
]


@pytest.mark.parametrize(
    ("mutate", "key"), [(m, k) for _, m, k in BAD_RANDOM], ids=[c[0] for c in BAD_RANDOM]
)
def test_bad_random_block_is_refused(
    tmp_path: Path, mutate: Callable[[dict[str, Any]], None], key: str
) -> None:
    data = random_base()
    mutate(data)
    path, err = refused(tmp_path, data)
    assert (err.path, err.key) == (str(path), key), err.reason


def test_broken_toml_and_missing_file(tmp_path: Path) -> None:
    broken = tmp_path / "broken.toml"
    broken.write_text("[scenario\nname = 'x'\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_scenario(broken)
    assert (info.value.path, info.value.key) == (str(broken), "<toml>")
    duplicate = tmp_path / "dup.toml"
    duplicate.write_text(to_toml(base()) + "\n[flock]\ndim = 2\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_scenario(duplicate)
    assert info.value.key == "<toml>"
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe[scenario]\n")
    with pytest.raises(ConfigError) as info:
        load_scenario(binary)
    assert info.value.key == "<toml>"
    missing = tmp_path / "missing.toml"
    with pytest.raises(ConfigError) as info:
        load_scenario(missing)
    assert (info.value.path, info.value.key) == (str(missing), "<file>")
    with pytest.raises(ConfigError) as info:
        load_scenario(tmp_path)  # a directory
    assert info.value.key == "<file>"


# ----------------------------------------------------------------------------- fuzzing

POSITIVE_FLOATS = ["sample_time_s", "max_speed_mps", "max_accel_mps2", "r_sep_m", "r_obs_m"]


@settings(max_examples=60, deadline=None)
@given(
    key=st.sampled_from(POSITIVE_FLOATS),
    value=st.one_of(
        st.floats(max_value=0.0, allow_nan=False),
        st.just(math.nan),
        st.just(math.inf),
        st.integers(max_value=0),
    ),
)
def test_fuzz_non_positive_limits(key: str, value: float) -> None:
    data = base()
    data["flock"][key] = value
    with pytest.raises(ConfigError) as info:
        scenario_from_mapping(data, "<fuzz>")
    assert (info.value.path, info.value.key) == ("<fuzz>", f"flock.{key}")


@settings(max_examples=60, deadline=None)
@given(
    r_sep=st.floats(min_value=1e-3, max_value=1e3),
    fraction=st.floats(min_value=1e-3, max_value=1.0),
)
def test_fuzz_r_comm_not_above_r_sep(r_sep: float, fraction: float) -> None:
    data = base()
    data["flock"]["r_sep_m"] = r_sep
    data["flock"]["r_comm_m"] = r_sep * fraction
    with pytest.raises(ConfigError) as info:
        scenario_from_mapping(data, "<fuzz>")
    assert info.value.key == "flock.r_comm_m"


@settings(max_examples=60, deadline=None)
@given(
    key=st.sampled_from(["horizon", "dim", "polygon_sides"]),
    value=st.one_of(
        st.booleans(), st.floats(), st.text(max_size=3), st.lists(st.integers(), max_size=2)
    ),
)
def test_fuzz_wrong_types_for_integers(key: str, value: object) -> None:
    data = base()
    data["flock"][key] = value
    with pytest.raises(ConfigError) as info:
        scenario_from_mapping(data, "<fuzz>")
    assert info.value.key == f"flock.{key}"


@settings(max_examples=60, deadline=None)
@given(
    row=st.integers(min_value=0, max_value=2),
    vector=st.one_of(
        st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=0, max_size=1),
        st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=3, max_size=4),
        st.tuples(st.just(math.nan), st.floats(-1, 1)).map(list),
        st.tuples(st.floats(-1, 1), st.sampled_from([math.inf, -math.inf])).map(list),
    ),
)
def test_fuzz_bad_vehicle_rows(row: int, vector: list[float]) -> None:
    data = base()
    data["vehicles"]["positions_m"][row] = vector
    with pytest.raises(ConfigError) as info:
        scenario_from_mapping(data, "<fuzz>")
    assert info.value.key == f"vehicles.positions_m[{row}]"


def test_mapping_is_not_mutated_and_is_copied() -> None:
    data = random_base()
    snapshot = copy.deepcopy(data)
    s = scenario_from_mapping(data, "<test>")
    data["vehicles"]["random"]["count"] = 1
    assert data != snapshot
    assert with_overrides(s, steps=3).initial_state.n == 6
