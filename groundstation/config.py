"""Strict TOML configuration: typed accessors that name the file and the dotted key.

Shared by scenario files (``sim.scenario``) and mission files
(``groundstation.missions``), with the ``[flock]`` and ``[admm]`` tables both have
(:func:`parse_flock_params`, :func:`parse_admm_params`): every accessor raises
:class:`~groundstation.errors.ConfigError` with the source, the dotted key and what is
wrong, so a broken file never silently becomes the defaults.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.control.params import SEPARATION_MODES, STOP_RULES, AdmmParams, FlockParams
from groundstation.errors import ConfigError

Rule = tuple[Callable[[Any], bool], str]
"""A check on a parsed value and the reason given when it fails."""

TIGHTENINGS = ("none", "lemma1")
"""Values of ``admm.tightening``."""


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read and parse a TOML file.

    Raises:
        ConfigError: Key ``"<file>"`` if the file cannot be read, ``"<toml>"`` if it
            is not UTF-8 TOML.
    """
    source = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(source, "<file>", f"cannot read the file: {e.strerror or e}") from e
    return parse_toml(raw, source)


def parse_toml(raw: bytes, source: str) -> dict[str, Any]:
    """Parse TOML bytes, raising :class:`ConfigError` for ``source``."""
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(source, "<toml>", f"not UTF-8 text: {e}") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(source, "<toml>", f"invalid TOML: {e}") from e


def dataclass_values(
    p: TomlParser, raw: object, cls: type[Any], prefix: str, rules: Mapping[str, Rule]
) -> dict[str, Any]:
    """Typed values of dataclass ``cls`` from table ``raw``; the type of each field is
    that of its default (bool, int, float or str), missing fields keep the default."""
    table = p.table(raw, prefix)
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    p.no_unknown(table, tuple(defaults), prefix)
    values: dict[str, Any] = {}
    for key, default in defaults.items():
        dotted = f"{prefix}.{key}"
        value = table.get(key, default)
        parsed: Any
        if isinstance(default, bool):
            parsed = p.boolean(value, dotted)
        elif isinstance(default, int):
            parsed = p.integer(value, dotted)
        elif isinstance(default, float):
            parsed = p.number(value, dotted)
        elif isinstance(default, str):
            parsed = p.string(value, dotted)
        else:  # pragma: no cover - a new field type needs a parser here
            raise TypeError(f"{cls.__name__}.{key}: unsupported field type")
        rule = rules.get(key)
        if rule is not None and not rule[0](parsed):
            raise ConfigError(p.source, dotted, f"{rule[1]}, got {parsed!r}")
        values[key] = parsed
    return values


def kind_of(value: object) -> str:
    """TOML-ish name of a value's type for error messages."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "a table"
    return f"a {type(value).__name__}"


@dataclass(frozen=True, slots=True)
class TomlParser:
    """Typed accessors that raise ConfigError(source, dotted key, reason)."""

    source: str

    def fail(self, key: str, reason: str) -> ConfigError:
        return ConfigError(self.source, key, reason)

    def table(self, value: object, key: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(key or "<root>", f"must be a table, got {kind_of(value)}")
        for sub in value:
            if not isinstance(sub, str):
                raise self.fail(key or "<root>", f"has a non-string key {sub!r}")
        return value

    def no_unknown(
        self, table: Mapping[str, object], allowed: tuple[str, ...], prefix: str
    ) -> None:
        for key in table:
            if key not in allowed:
                dotted = f"{prefix}.{key}" if prefix else key
                raise self.fail(dotted, f"unknown key; allowed: {', '.join(allowed)}")

    def required(self, table: Mapping[str, object], key: str, prefix: str) -> object:
        dotted = f"{prefix}.{key}" if prefix else key
        if key not in table:
            raise self.fail(dotted, "missing")
        return table[key]

    def boolean(self, value: object, key: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(key, f"must be a boolean, got {kind_of(value)}")
        return value

    def integer(self, value: object, key: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"must be an integer, got {kind_of(value)}")
        return value

    def number(self, value: object, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"must be a number, got {kind_of(value)}")
        out = float(value)
        if not math.isfinite(out):
            raise self.fail(key, f"must be finite, got {out}")
        return out

    def string(self, value: object, key: str) -> str:
        if not isinstance(value, str):
            raise self.fail(key, f"must be a string, got {kind_of(value)}")
        return value

    def vector(self, value: object, dim: int, key: str) -> np.ndarray:
        if not isinstance(value, list):
            raise self.fail(key, f"must be an array of {dim} numbers, got {kind_of(value)}")
        if len(value) != dim:
            raise self.fail(key, f"must have flock.dim = {dim} entries, got {len(value)}")
        return np.array([self.number(v, key) for v in value], dtype=np.float64)

    def matrix(self, value: object, dim: int, key: str) -> np.ndarray:
        if not isinstance(value, list):
            raise self.fail(key, f"must be an array of {dim}-vectors, got {kind_of(value)}")
        if len(value) == 0:
            raise self.fail(key, "must list at least one vehicle")
        rows = [self.vector(row, dim, f"{key}[{i}]") for i, row in enumerate(value)]
        return np.stack(rows)


# Per-field rules of FlockParams/AdmmParams: (predicate, reason when it fails).

_FLOCK_RULES: dict[str, Rule] = {
    "dim": (lambda v: v in (2, 3), "must be 2 or 3"),
    "sample_time_s": (lambda v: v > 0.0, "must be > 0"),
    "horizon": (lambda v: v >= 2, "must be >= 2"),
    "max_speed_mps": (lambda v: v > 0.0, "must be > 0"),
    "max_accel_mps2": (lambda v: v > 0.0, "must be > 0"),
    "r_sep_m": (lambda v: v > 0.0, "must be > 0"),
    "r_comm_m": (lambda v: v > 0.0, "must be > 0"),
    "r_obs_m": (lambda v: v > 0.0, "must be > 0"),
    "q_position": (lambda v: v >= 0.0, "must be >= 0"),
    "q_velocity": (lambda v: v >= 0.0, "must be >= 0"),
    "r_input": (lambda v: v > 0.0, "must be > 0 (R must be positive definite)"),
    "polygon_sides": (lambda v: v >= 4, "must be >= 4"),
}
_ADMM_RULES: dict[str, Rule] = {
    "rho": (lambda v: v > 0.0, "must be > 0"),
    "max_iterations": (lambda v: v >= 1, "must be >= 1"),
    "epsilon": (lambda v: v > 0.0, "must be > 0"),
    "tightening": (lambda v: v in TIGHTENINGS, f"must be one of {', '.join(TIGHTENINGS)}"),
    "margin_m": (lambda v: v >= 0.0, "must be >= 0"),
    "separation": (
        lambda v: v in SEPARATION_MODES,
        f"must be one of {', '.join(SEPARATION_MODES)}",
    ),
    "stop": (lambda v: v in STOP_RULES, f"must be one of {', '.join(STOP_RULES)}"),
}


def parse_flock_params(p: TomlParser, raw: object) -> FlockParams:
    """[flock] table → :class:`FlockParams` (also used by mission files)."""
    values = dataclass_values(p, raw, FlockParams, "flock", _FLOCK_RULES)
    if values["r_comm_m"] <= values["r_sep_m"]:
        raise ConfigError(
            p.source,
            "flock.r_comm_m",
            f"must exceed flock.r_sep_m = {values['r_sep_m']:g}, got {values['r_comm_m']:g}",
        )
    return FlockParams(**values)


def parse_admm_params(p: TomlParser, raw: object) -> AdmmParams:
    """[admm] table → :class:`AdmmParams` (also used by mission files)."""
    return AdmmParams(**dataclass_values(p, raw, AdmmParams, "admm", _ADMM_RULES))
