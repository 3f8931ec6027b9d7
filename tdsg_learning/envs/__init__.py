"""Maze worlds: layouts (`maze`), names (`registry`), the MuJoCo adapter (`env`), tasks, the oracle.

`make`, `MazeEnv` and the name helpers are re-exported here because almost every
caller wants exactly those: `from tdsg_learning import envs; envs.make("pointmaze-medium")`.
"""

from tdsg_learning.envs.env import (
    ANT_FIELDS,
    POINT_FIELDS,
    MazeEnv,
    StepResult,
    VisualMazeEnv,
    make,
    simulator_class,
)
from tdsg_learning.envs.registry import ENV_NAMES, VISUAL_ENV_NAMES, parse_name

__all__ = [
    "ANT_FIELDS",
    "ENV_NAMES",
    "POINT_FIELDS",
    "MazeEnv",
    "StepResult",
    "VISUAL_ENV_NAMES",
    "VisualMazeEnv",
    "make",
    "parse_name",
    "simulator_class",
]
