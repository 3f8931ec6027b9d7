"""The environment names this project knows, and how a name splits into body and maze.

Two kinds of names: the named mazes (`pointmaze-medium`, ...: `ENV_NAMES`) and a maze from a
ROS map file, `pointmaze@PATH` / `antmaze@PATH` (`tdsg_learning.envs.maps`; `with_map` builds
one from `--env` + `--map`).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

ENV_NAMES: tuple[str, ...] = (
    "pointmaze-umaze",
    "pointmaze-medium",
    "pointmaze-large",
    "pointmaze-giant",
    "antmaze-medium",
    "antmaze-large",
)
# Camera versions of four mazes (OGBench's visual-* names): the same maze, suites and random pairs,
# observed through `envs.camera` (`envs.visual.VisualMazeEnv`); everything else treats them as
# the maze after the prefix.
VISUAL_PREFIX = "visual-"
VISUAL_ENV_NAMES: tuple[str, ...] = tuple(
    VISUAL_PREFIX + n for n in ("pointmaze-medium", "pointmaze-large", "antmaze-medium", "antmaze-large")
)
FAMILIES = ("pointmaze", "antmaze")
SCALES = {"point": 1.0, "ant": 4.0}  # metres per maze cell in the simulator
MAP_HELP = "a ROS map (map_server .yaml + PGM/PNG, or a text grid) as the maze; --env then names the family"


def is_map_env(name: str) -> bool:
    """Is `name` a maze from a map file (`pointmaze@PATH`)?"""
    return "@" in name


def is_visual(name: str) -> bool:
    """Is `name` one of the camera envs (`visual-pointmaze-medium`, ...)?"""
    return name in VISUAL_ENV_NAMES


def state_name(name: str) -> str:
    """The state env a name simulates: 'visual-antmaze-large' -> 'antmaze-large'; others unchanged."""
    return name.removeprefix(VISUAL_PREFIX) if is_visual(name) else name


def parse_name(name: str) -> tuple[str, str]:
    """'pointmaze-medium' -> ('point', 'medium'); 'pointmaze@maps/a.yaml' -> ('point', 'maps/a.yaml');
    'visual-pointmaze-medium' -> ('point', 'medium')."""
    name = state_name(name)
    if is_map_env(name):
        family, _, path = name.partition("@")
        if family not in FAMILIES or not path:
            raise ValueError(
                f"unknown environment {name!r}: a map env is {' or '.join(f + '@MAP' for f in FAMILIES)}"
            )
        return family.removesuffix("maze"), path
    if name not in ENV_NAMES:
        raise ValueError(
            f"unknown environment {name!r}; expected one of {', '.join(ENV_NAMES + VISUAL_ENV_NAMES)} "
            "or pointmaze@MAP.yaml"
        )
    body, maze = name.split("-", 1)
    return body.removesuffix("maze"), maze


def with_map(env: str, map_path: str | None) -> str:
    """`--env` + `--map` as one env name: ('pointmaze', 'maps/a.yaml') -> 'pointmaze@/abs/maps/a.yaml'.

    Without a map the name is returned as is (a map env's path made absolute). `env` may be the
    family (`pointmaze`) or any env of it (`pointmaze-medium`: its maze is replaced)."""
    if not map_path:
        return canonical(env) if is_map_env(env) else env
    family = env.split("@", 1)[0].split("-", 1)[0]
    if family not in FAMILIES:
        raise ValueError(f"--map needs a maze family as --env ({' or '.join(FAMILIES)}), got {env!r}")
    return f"{family}@{Path(map_path).expanduser().resolve()}"


def canonical(name: str) -> str:
    """The recorded form of a name: map paths absolute, named mazes unchanged."""
    if not is_map_env(name):
        return name
    family, _, path = name.partition("@")
    return f"{family}@{Path(path).expanduser().resolve()}"


def label(name: str) -> str:
    """A short name for file names and titles: a named maze as it is, a map env as its family and the
    map file's stem (`pointmaze@/abs/maps/office.yaml` -> `pointmaze@office`).

    The full name is a path: joined into a file name it made nested directories and titles that
    were mostly path. Characters other than letters, digits, `.`, `_` and `-` in the stem become
    `_`, so the label is one safe path component on any file system. Records (JSON, config) keep
    the full name; the label only names things."""
    if not is_map_env(name):
        return name
    family, _, path = name.partition("@")
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", Path(path).stem) or "map"
    return f"{family}@{stem}"


def hparams_name(name: str) -> str:
    """The name the per-env hyperparameter tables know (`pointmaze-map` for a map env's family; a
    visual env's maze for it)."""
    name = state_name(name)
    if not is_map_env(name):
        return name
    return name.split("@", 1)[0] + "-map"


def maze_geometry(name: str):
    """The `MazeGeometry` of any env name, at its body's simulator scale."""
    from tdsg_learning.envs.maze import geometry

    body, maze = parse_name(name)
    if is_map_env(name):
        from tdsg_learning.envs import maps

        return maps.load(maze).geometry(SCALES[body])
    return geometry(maze, scale=SCALES[body])


def same_env(a: str, b: str) -> bool:
    """Is `a` the env `b` names? Equal names, or map envs (either) with the same body and layout."""
    if a == b:
        return True
    if not (is_map_env(a) or is_map_env(b)):
        return False
    return parse_name(a)[0] == parse_name(b)[0] and same_maze(a, b)


def same_maze(a: str, b: str) -> bool:
    """Do two env names simulate the same layout? (Named mazes by name; maps by their layout hash.)"""
    if not (is_map_env(a) or is_map_env(b)):
        return parse_name(a)[1] == parse_name(b)[1]
    ga, gb = maze_geometry(a), maze_geometry(b)
    return ga.maze_map == gb.maze_map


def map_notes(name: str) -> list[str]:
    """What loading a map env's file changed, one line each (`map FILE: NOTE`); [] for named mazes.

    Loading walls off free cells the robot cannot reach from the largest free region and adds a
    wall ring around free border cells; train, eval and collect print these lines, so a maze that
    differs from the drawing says so where it is used."""
    if not is_map_env(name):
        return []
    from tdsg_learning.envs import maps

    grid = maps.load(parse_name(name)[1])
    return [f"map {grid.path}: {note}" for note in grid.notes]


def print_map_notes(name: str, stream: Any = None) -> None:
    """`map_notes(name)` on stderr (or `stream`)."""
    for line in map_notes(name):
        print(line, file=stream if stream is not None else sys.stderr)
