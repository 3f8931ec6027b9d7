"""Does a dataset fit the environment a run is trained for? Checked before training (issues 13, 31).

`tdsg train --env E` used to accept a 6- or 3-column dataset for pointmaze-medium, or an unknown
`--env pointmaze-foo`, train to the end and fail only at evaluation. `check_env` and
`check_dataset` answer from the env registry and the observation layouts alone (no MuJoCo
model is built), in one line naming the file, the env and what differs.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

# Action sizes of gymnasium-robotics' bodies (PointMaze: force x/y; AntMaze: 8 hip/ankle torques).
ACT_DIMS: dict[str, int] = {"point": 2, "ant": 8}
# Column names a dataset gets when its file names none (OGBench/D4RL .npz, `dataset._check`).
_GENERIC = re.compile(r"^obs(\[\d+\]|\d+)$")


def check_env(env_name: str) -> tuple[list[str], int]:
    """(observation fields, act_dim) of a known env; ValueError listing the known names otherwise."""
    from tdsg_learning.envs import ANT_FIELDS, POINT_FIELDS, parse_name

    body, _maze = parse_name(env_name)  # ValueError: unknown environment ... expected one of ...
    return list(POINT_FIELDS if body == "point" else ANT_FIELDS), ACT_DIMS[body]


def check_dataset(data: Any, env_name: str, path: Any) -> None:
    """The dataset's env, observation size and names, and action size against `env_name`."""
    fields, act_dim = check_env(env_name)
    meta = dict(getattr(data, "metadata", None) or {})
    recorded = meta.get("env")
    from tdsg_learning.envs import registry

    # A camera env (visual-*) trains on data recorded on its state maze with the camera on.
    camera_env = registry.is_visual(env_name) and bool(recorded) and registry.same_env(
        recorded, registry.state_name(env_name))  # fmt: skip
    if recorded and not registry.same_env(recorded, env_name) and not camera_env:
        raise ValueError(f"{path} was recorded on '{recorded}', not --env '{env_name}'")
    if registry.is_visual(env_name):
        check_frames(data, env_name, path)
    obs_dim = int(np.shape(data.observations)[1])
    if obs_dim != len(fields):
        raise ValueError(
            f"{path}: observations have {obs_dim} columns, but {env_name} observes {len(fields)} "
            f"({', '.join(fields)})"
        )
    names = [str(f) for f in meta.get("observation_fields") or []]
    if names and not all(_GENERIC.match(n) for n in names) and names != fields:
        raise ValueError(
            f"{path}: observation fields {names} are not {env_name}'s {fields} "
            "(name the columns in the topic map's `names:` when converting the bag)"
        )
    got_act = int(np.shape(data.actions)[1])
    if got_act != act_dim:
        raise ValueError(f"{path}: actions have {got_act} columns, but {env_name} takes {act_dim}")


def check_frames(data: Any, env_name: str, path: Any) -> None:
    """A camera env's dataset frames, where it has any, against the env's camera (envs.camera defaults:
    64x64 follow view), so that a run is not trained on frames it will never see at evaluation."""
    from tdsg_learning.envs.camera import CameraConfig

    images = getattr(data, "images", None)
    if images is None:
        return  # a state method on the camera env's maze: it reads the state vectors
    cam = CameraConfig()
    want = (cam.height, cam.width, 3)
    if tuple(images.shape[1:]) != want:
        fix = f"convert with `resize: [{cam.height}, {cam.width}]` in the topic map"
        got = list(images.shape[1:])
        raise ValueError(f"{path}: images are {got}, but {env_name}'s camera gives {list(want)} ({fix})")
    meta = dict(getattr(data, "metadata", None) or {})
    view = (meta.get("collector") or {}).get("camera_view")
    if view is not None and view != cam.view:
        raise ValueError(f"{path}: frames recorded with camera_view {view!r}; {env_name} sees {cam.view!r}")


# Every body's actuators take [-1, 1] (gymnasium-robotics' PointMaze force, the ant's torques); the
# collector clips its noisy PD/expert actions to it, as OGBench's data does.
ACT_BOUND = 1.0
# How far past the bound a value may be before it is an error: float noise of a converter or a
# D4RL file's 1.0000001, not the ±50 of a dataset in other units.
ACT_SLACK = 0.05


def check_actions(data: Any, env_name: str, path: Any, clip: bool = False) -> tuple[Any, int]:
    """The dataset with actions inside the env's bounds, and how many values were clipped.

    Values beyond the bound by more than `ACT_SLACK` are refused naming the file and field (the
    simulator clips them, so the policy would learn commands the robot never executes), unless
    `clip`: then every value outside [-1, 1] is clipped and counted."""
    import dataclasses

    act = np.asarray(data.actions)
    outside = np.abs(act) > ACT_BOUND
    n = int(outside.sum())
    if n == 0:
        return data, 0
    worst = float(np.abs(act).max())
    if not clip:
        if worst <= ACT_BOUND + ACT_SLACK:
            return data, 0
        rows = int(outside.any(axis=1).sum())
        raise ValueError(
            f"{path}: field 'actions' has {n} values in {rows} of {act.shape[0]} rows outside {env_name}'s "
            f"action bounds [-{ACT_BOUND:g}, {ACT_BOUND:g}] (largest |a| {worst:.3g}); "
            "pass --clip-actions to clip them"
        )
    clipped = np.clip(act, -ACT_BOUND, ACT_BOUND).astype(act.dtype, copy=False)
    return dataclasses.replace(data, actions=clipped), n
