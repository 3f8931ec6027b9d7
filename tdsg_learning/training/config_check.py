"""Type and range checks for agent configs, before anything is written (issue 13).

Every agent's `Config` is a dataclass with annotated fields (docs/INTERFACES.md, "Agents and
trainer"). This module checks values against those annotations and against the range rules
below, so that a bad `tdsg train --set KEY=VALUE`, a bad bench override or a hand-edited
config.json fails with one line naming the field instead of training the wrong model
(`use_anchors="False"` is a non-empty string, so truthy), skipping a stage (`psi_steps=-1`) or
crashing mid-run (`batch_size=0`).

- `check_overrides(config_cls, overrides, where)`: names and types of raw override values
  (JSON from the CLI, YAML from a bench config), before the agent's `config_for` sees them.
  Booleans are JSON `true`/`false` only; integers are not booleans; floats take integers and
  must be finite; `tuple[int, ...]` takes a list. Returns the values converted (list → tuple,
  int → float for float fields).
- `check_config(config, where)`: every field of a resolved config, by type and range.
- `resolve(agent, preset, env, overrides)`: both around `agent.config_for`.
- `check_record(record, path, config_of)`: a run directory's config.json (method, env, dims, fields,
  and with `config_of` its config against the method's Config).

The rules are keyed by field name (exact names first, then name patterns), so they cover every
agent without the agent modules knowing about them; a field with no rule is checked by type only.
Rules that only one agent's fields need (a string's choices, cross-field rules) are that agent's
own: its Config's `__post_init__` raises ValueError, which `resolve` and `check_stored` report
naming the method or the file. This module is handed the agent (or a lookup of its Config) and
never imports the agents package, which imports training (test/system/test_layout.py).
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Callable
from typing import Any


class ConfigError(ValueError):
    """A config value of the wrong type or out of range; the message names the field."""


Check = Callable[[Any], str | None]  # None when fine, else what the value must be


def _at_least(lo: float) -> Check:
    return lambda v: None if v >= lo else f"must be >= {lo:g}"


def _above(lo: float) -> Check:
    return lambda v: None if v > lo else f"must be > {lo:g}"


def _open_unit(v: float) -> str | None:
    return None if 0.0 < v < 1.0 else "must be in (0, 1)"


def _closed_unit(v: float) -> str | None:
    return None if 0.0 <= v <= 1.0 else "must be in [0, 1]"


def _half_open_unit(v: float) -> str | None:
    return None if 0.0 < v <= 1.0 else "must be in (0, 1]"


def _below_one(v: float) -> str | None:
    return None if 0.0 <= v < 1.0 else "must be in [0, 1)"


def _widths(v: tuple[int, ...]) -> str | None:
    return None if len(v) >= 1 and all(w >= 1 for w in v) else "must be a non-empty list of widths >= 1"


def _offsets(v: tuple[int, ...]) -> str | None:
    return (
        None if len(v) >= 1 and all(o >= 1 for o in v) else "must be null or a non-empty list of steps >= 1"
    )


# Exact field names (string choices are each agent's own: its Config.__post_init__).
_EXACT: dict[str, Check] = {
    "hidden": _widths,
    "batch_size": _at_least(1),
    "lr": _above(0.0),
    "target_tau": _half_open_unit,
    "psi_target_tau": _half_open_unit,
    "vae_kappa": _closed_unit,
    "awr_max_weight": _above(0.0),
    "anchor_delta": _above(0.0),
    "subgoal_distance": _at_least(0.0),
    "subgoal_window": _above(0.0),
    "subgoal_max_offset": _at_least(1),
    "subgoal_offsets": _offsets,
    "planning_num_recursions": _at_least(0),
    # Learner schedules (training.schedules): fractions of a stage, a Polyak rate, a final lr.
    "lr_min": _at_least(0.0),
    "lr_decay_last": _closed_unit,
    "actor_ema": _below_one,
    "actor_ema_start": _below_one,
}
# Name patterns, tried in order when no exact rule exists.
_PATTERNS: list[tuple[re.Pattern[str], Check]] = [
    (re.compile(r"(^|_)steps$"), _at_least(1)),  # gradient steps, subgoal offsets (HIQL's k)
    (re.compile(r"(^|_)discount$"), _open_unit),
    (re.compile(r"(^|_)expectile$"), _open_unit),
    (re.compile(r"_ensemble$"), _at_least(1)),
    (re.compile(r"_dim$"), _at_least(1)),
    (re.compile(r"(^|_)p_(current|trajectory|random)$"), _closed_unit),
    (re.compile(r"(^|_)(alpha|beta|temperature)$"), _at_least(0.0)),
    (re.compile(r"^planning_num_"), _at_least(1)),
]
_MIX = re.compile(r"^(.*?)p_(current|trajectory|random)$")


def _rule(name: str) -> Check | None:
    if name in _EXACT:
        return _EXACT[name]
    for pattern, check in _PATTERNS:
        if pattern.search(name):
            return check
    return None


# -- types -------------------------------------------------------------------------------------------
def _type_name(tp: Any) -> str:
    if tp is bool:
        return "true or false (JSON)"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a finite number"
    if tp is str:
        return "a string"
    origin = typing.get_origin(tp)
    if origin is tuple:
        return f"a list of {_type_name(typing.get_args(tp)[0]).removeprefix('an ').removeprefix('a ')}s"
    if origin in (typing.Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _type_name(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", str(tp))


class _Mismatch(Exception):
    pass


def _convert(value: Any, tp: Any) -> Any:
    """`value` as type `tp`, or raise _Mismatch (no silent conversions beyond int → float)."""
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _Mismatch
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _Mismatch
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise _Mismatch
            return float(value)
        raise _Mismatch
    if tp is str:
        if isinstance(value, str):
            return value
        raise _Mismatch
    origin = typing.get_origin(tp)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise _Mismatch
        args = typing.get_args(tp)
        item = args[0] if args else Any
        return tuple(_convert(v, item) for v in value)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a)
            except _Mismatch:
                continue
        raise _Mismatch
    return value  # Any or an annotation this module does not know: left to the agent


def _hints(config_cls: type) -> dict[str, Any]:
    return typing.get_type_hints(config_cls)


def _field(where: str, name: str) -> str:
    return f"{where}: config field '{name}'" if where else f"config field '{name}'"


def check_value(config_cls: type, name: str, value: Any, where: str = "") -> Any:
    """One field's value checked by type and range; returns it converted."""
    hints = _hints(config_cls)
    if name not in hints:
        known = ", ".join(sorted(f.name for f in dataclasses.fields(config_cls)))
        raise ConfigError(f"{_field(where, name)}: unknown field (known: {known})")
    try:
        out = _convert(value, hints[name])
    except _Mismatch:
        raise ConfigError(f"{_field(where, name)} = {value!r}: expected {_type_name(hints[name])}") from None
    rule = _rule(name)
    problem = rule(out) if rule is not None and out is not None else None
    if problem:
        raise ConfigError(f"{_field(where, name)} = {value!r}: {problem}")
    return out


def check_overrides(config_cls: type, overrides: dict[str, Any], where: str = "--set") -> dict[str, Any]:
    """Raw override values checked by name, type and range; returns them converted."""
    return {k: check_value(config_cls, k, v, where) for k, v in overrides.items()}


def check_config(config: Any, where: str = "") -> None:
    """Every field of a resolved config by type and range, and each goal mix summing to 1."""
    cls = type(config)
    if not dataclasses.is_dataclass(config):
        raise ConfigError(f"{where or 'config'}: not a dataclass config ({cls.__name__})")
    mixes: dict[str, dict[str, float]] = {}
    for f in dataclasses.fields(config):
        value = check_value(cls, f.name, getattr(config, f.name), where)
        m = _MIX.match(f.name)
        if m and isinstance(value, float):
            mixes.setdefault(m.group(1), {})[f.name] = value
    for prefix, parts in mixes.items():
        if len(parts) >= 2 and abs(sum(parts.values()) - 1.0) > 1e-6:
            listed = " + ".join(f"{k} ({v:g})" for k, v in sorted(parts.items()))
            name = f"{prefix}p_*" if prefix else "p_*"
            raise ConfigError(f"{_field(where, name)}: goal probabilities {listed} must sum to 1")


def check_stored(config_cls: type, stored: Any, where: str) -> dict[str, Any]:
    """The `config` object of a config.json against the method's Config; returns it converted."""
    if not isinstance(stored, dict):
        raise ConfigError(f"{where}: 'config' must be a JSON object, got {type(stored).__name__}")
    out = check_overrides(config_cls, stored, where)
    try:
        config = config_cls(**out)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: 'config': {exc}") from None
    check_config(config, where)
    return out


def resolve(agent: Any, preset: str, env: str, overrides: dict[str, Any], where: str = "--set") -> Any:
    """`agent.config_for(preset, env, **overrides)` with every value checked by type and range.

    `agent` is a method module (tdsg_learning.agents.base.Agent: its `Config`, `config_for` and
    `Policy.method`, the name errors carry)."""
    values = check_overrides(agent.Config, overrides, where)
    try:
        config = agent.config_for(preset, env, **values)
    except (TypeError, ValueError) as exc:  # the agent's own checks (__post_init__, unknown fields)
        raise ConfigError(f"{agent.Policy.method} config: {exc}") from None
    check_config(config, where)
    return config


def check_record(record: Any, path: Any, config_of: Callable[[str], type] | None = None) -> dict[str, Any]:
    """A run's config.json, parsed: the fields `agents.load_policy` and the CLI rely on, by type.

    `config_of(method)` (the registry's lookup; ValueError for an unknown method) adds the method's
    name and its `config` checked against that Config; without it `method` must be a name.
    Returns the record (its `config` in JSON form).
    """
    where = str(path)
    if not isinstance(record, dict):
        raise ConfigError(f"{where}: expected a JSON object, got {type(record).__name__}")
    method = record.get("method")
    if not (isinstance(method, str) and method):
        raise ConfigError(f"{where}: field 'method': {method!r}: expected a method name")
    if config_of is not None:
        try:
            config_cls = config_of(method)
        except ValueError as exc:
            raise ConfigError(f"{where}: field 'method': {exc}") from None
    for key in ("env", "preset"):
        if key in record and not (isinstance(record[key], str) and record[key]):
            raise ConfigError(f"{where}: '{key}' = {record[key]!r}: expected a non-empty string")
    if not isinstance(record.get("env"), str):
        raise ConfigError(f"{where}: no 'env' field")
    for key in ("obs_dim", "act_dim"):
        v = record.get(key)
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            raise ConfigError(f"{where}: '{key}' = {v!r}: expected an integer >= 1")
    fields = record.get("observation_fields")
    if not (isinstance(fields, list) and all(isinstance(f, str) for f in fields)):
        raise ConfigError(f"{where}: 'observation_fields' = {fields!r}: expected a list of strings")
    if len(fields) != record["obs_dim"]:
        raise ConfigError(
            f"{where}: 'observation_fields' has {len(fields)} names for obs_dim {record['obs_dim']}"
        )
    if config_of is not None:
        check_stored(config_cls, record.get("config"), where)
    return record
