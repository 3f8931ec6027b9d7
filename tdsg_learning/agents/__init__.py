"""Agents: one module per method, each with `Config`, `config_for`, `build_networks`, `stages`, `Policy`.

The contract is written down in docs/INTERFACES.md ("Agents and trainer").
`tdsg train --method NAME` and `tdsg_learning.training.policy.load` find a method's
module as `tdsg_learning.agents.<NAME>`.
"""

from __future__ import annotations

import importlib
from types import ModuleType

# Every method `tdsg train --method` accepts; a module tdsg_learning/agents/<name>.py each.
METHODS: tuple[str, ...] = ("tdsg", "gcbc", "gciql", "gcivl", "hiql", "hilp", "hilp_plan")


def agent_module(method: str) -> ModuleType:
    """The module of a method in METHODS (`tdsg_learning.agents.<method>`); ValueError otherwise."""
    if method not in METHODS:  # e.g. "_baseline": a module of helpers, not a method
        raise ValueError(f"unknown method '{method}' (known: {', '.join(METHODS)})")
    return importlib.import_module(f"tdsg_learning.agents.{method}")
