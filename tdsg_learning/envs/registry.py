"""The environment names this project knows, and how a name splits into body and maze."""

from __future__ import annotations

ENV_NAMES: tuple[str, ...] = (
    "pointmaze-umaze",
    "pointmaze-medium",
    "pointmaze-large",
    "pointmaze-giant",
    "antmaze-medium",
    "antmaze-large",
)


def parse_name(name: str) -> tuple[str, str]:
    """'pointmaze-medium' -> ('point', 'medium'); clear error on unknown names."""
    if name not in ENV_NAMES:
        raise ValueError(f"unknown environment {name!r}; expected one of {', '.join(ENV_NAMES)}")
    body, maze = name.split("-", 1)
    return body.removesuffix("maze"), maze
