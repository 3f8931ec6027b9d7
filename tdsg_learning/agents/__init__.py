"""Agents, and the one registry of methods: training, loading and the CLI all find a method here.

A method is a module with `Config`, `config_for`, `build_networks`, `stages` and `Policy`
(`tdsg_learning.agents.base.Agent`; docs/INTERFACES.md, "Agents and trainer"). Adding one is one
new module plus its name in `METHODS` (or, from outside this package, one `register` call).
`tdsg train --method NAME` resolves its config with `resolve_config`, hands `agent_module(NAME)` to
`training.trainer.train`, and `load_policy(run_dir)` builds a run's `Policy` from the method its
config.json names. The training package never looks a method up itself (test/system/test_layout.py).

This module imports neither torch nor the agent modules at import time (`tdsg --help` reads
`methods()`); a method's module is imported when it is first asked for.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the types only: importing base pulls in torch
    from tdsg_learning.agents.base import Agent, BasePolicy

# The built-in methods `tdsg train --method` accepts; a module tdsg_learning/agents/<name>.py each.
METHODS: tuple[str, ...] = ("tdsg", "gcbc", "gciql", "gcivl", "hiql", "hilp", "hilp_plan")
# Methods registered at run time (`register`): name -> importable module path.
_REGISTERED: dict[str, str] = {}


def methods() -> tuple[str, ...]:
    """Every method name known now: the built-in ones, then the registered ones."""
    return METHODS + tuple(n for n in _REGISTERED if n not in METHODS)


def register(name: str, module: str) -> None:
    """Make `module` (an importable path whose `Policy.method` is `name`) the method `name`.

    The module is imported on first use, so a bad one fails there with its name."""
    if not name.isidentifier() or name in METHODS:
        raise ValueError(f"register: method name {name!r} must be an identifier and not a built-in one")
    _REGISTERED[name] = module


def agent_module(method: str) -> Agent:
    """The module of a known method (`methods()`); ValueError naming the known ones otherwise."""
    if method in METHODS:  # e.g. not "_baseline" or "base": modules of helpers, not methods
        path = f"tdsg_learning.agents.{method}"
    elif method in _REGISTERED:
        path = _REGISTERED[method]
    else:
        raise ValueError(f"unknown method {method!r} (known: {', '.join(methods())})")
    module: Any = importlib.import_module(path)
    named = getattr(getattr(module, "Policy", None), "method", None)
    if named != method:  # the name config.json records comes from Policy.method
        raise ValueError(f"method {method!r}: {path}.Policy.method is {named!r}, expected {method!r}")
    return module


def resolve_config(
    method: str, preset: str, env: str, overrides: dict[str, Any], where: str = "--set"
) -> Any:
    """`method`'s config for a preset and env with `overrides`, every value checked (config_check)."""
    from tdsg_learning.training import config_check

    return config_check.resolve(agent_module(method), preset, env, overrides, where)


def read_record(run_dir: str | Path) -> dict[str, Any]:
    """A run's config.json checked in full: the run's fields (`rundir.read_record`) and its config
    against the method's `Config`. ValueError/FileNotFoundError naming the file."""
    from tdsg_learning.training import rundir

    return rundir.read_record(run_dir, lambda method: agent_module(method).Config)


def load_policy(run_dir: str | Path, device: str = "cpu", deploy: dict[str, Any] | None = None) -> BasePolicy:
    """The trained policy of a run directory, built by the method config.json names.

    `deploy` overrides config fields that only the policy reads (the method's DEPLOYMENT_FIELDS,
    e.g. TDSG's direct_goal); anything else is a ValueError naming the field."""
    from tdsg_learning.training import config_check

    # Method, dims, fields and every config value checked first, so a bad file is one clear error.
    record = read_record(run_dir)
    agent = agent_module(record["method"])
    if deploy:
        allowed: tuple[str, ...] = getattr(agent, "DEPLOYMENT_FIELDS", ())
        for key in deploy:
            if key not in allowed:
                can = ", ".join(allowed) if allowed else "none"
                method = record["method"]
                raise ValueError(f"--set {key}: not a deployment setting of {method} (those: {can})")
        values = config_check.check_overrides(agent.Config, deploy, "--set")
        record = {**record, "config": {**record["config"], **values}}
    return agent.Policy(Path(run_dir), record, device=device)
