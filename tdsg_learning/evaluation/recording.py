"""Recorded rollouts for videos and figures: episodes stepped in lockstep, recording the body path,
the policy's subgoals and (rendering) frames into `viz.media.Rollout`s.

Moved here from `tdsg_learning.viz.media`, so that viz (drawing, GIF writing) imports nothing of
evaluation while evaluation draws through viz.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from tdsg_learning.evaluation.rollouts import EpisodeSpec, Policy, body_xy, frame_inputs, reads_frames
from tdsg_learning.viz.media import ANT_FRAME_SIZE, FRAME_SIZE, MAX_FRAMES, Rollout

# The ant's frames look straight down on the whole maze: gymnasium's Ant camera sits 4 m from the
# maze centre at a low angle and, in a 32-48 m maze, sees only floor or the inside of a wall.
# Camera distance per metre of the maze's longer side: MuJoCo's 45° field of view shows 0.83 m of
# floor per metre of distance, so 1.25 fits the maze with a margin.
OVERVIEW_DISTANCE = 1.25


def _set_up_renderer(env: Any, size: int) -> None:
    """Render at size × size (and the ant from above), set before the first frame (no viewer yet).

    The settings go into gymnasium's MujocoRenderer, which applies them when it builds its viewer."""
    inner = getattr(env, "_mj", None)
    renderer = getattr(inner, "mujoco_renderer", None)
    if renderer is None or getattr(renderer, "_viewers", {}):
        return
    renderer.width, renderer.height = size, size
    if getattr(env, "body", "point") == "ant":
        maze = env.maze
        rows, cols = np.asarray(maze.maze_map).shape
        centre = (np.asarray(maze.cell_to_xy(0, 0)) + np.asarray(maze.cell_to_xy(rows - 1, cols - 1))) / 2
        renderer.default_cam_config = {
            "distance": OVERVIEW_DISTANCE * max(rows, cols) * float(maze.scale),
            "elevation": -90.0,
            "azimuth": 90.0,
            "lookat": np.array([centre[0], centre[1], 0.0]),
        }


class CameraFrames:
    """The sim camera's frames of a pool of envs: a camera env's own camera, else a `Camera` made for
    the state env (the frames a camera on the body would see; its renderer is closed by `close`)."""

    def __init__(self, pool: Sequence[Any]) -> None:
        from tdsg_learning.envs.camera import Camera

        self._made = [None if hasattr(e, "image") else Camera(e) for e in pool]
        self._render: list[Callable[[], np.ndarray]] = [
            e.image if cam is None else cam.render for e, cam in zip(pool, self._made, strict=True)
        ]
        self._goal: list[Callable[[], np.ndarray]] = [
            e.goal_image if cam is None else cam.render_goal for e, cam in zip(pool, self._made, strict=True)
        ]

    def frame(self, j: int) -> np.ndarray:
        return self._render[j]()

    def goal(self, j: int) -> np.ndarray:
        return self._goal[j]()

    def close(self) -> None:
        for cam in self._made:
            if cam is not None:
                cam.close()


def _open_pool(env_name: str, specs: Sequence[EpisodeSpec], render: bool) -> tuple[list[Any], np.ndarray]:
    """One env per episode, its renderer set up before the first frame, reset to the episode's start:
    the envs and their first observations."""
    from tdsg_learning import envs

    pool = [envs.make(env_name, render_mode="rgb_array" if render else None) for _ in specs]
    if render:
        for e in pool:
            _set_up_renderer(e, ANT_FRAME_SIZE if e.body == "ant" else FRAME_SIZE)
    obs = np.stack(
        [
            e.reset(start_cell=s.start_cell, goal_cell=s.goal_cell, seed=s.seed)
            for e, s in zip(pool, specs, strict=True)
        ]
    )
    return pool, obs


def _close_pool(pool: Sequence[Any], cameras: CameraFrames | None) -> None:
    if cameras is not None:
        cameras.close()  # before the envs: a camera env's close closes its own camera
    for e in pool:
        close = getattr(e, "close", None)
        if close is not None:
            close()


def record_rollouts(
    policy: Policy,
    env_name: str,
    specs: Sequence[EpisodeSpec],
    render: bool = False,
    max_steps: int | None = None,
    camera_frames: bool = False,
) -> list[Rollout]:
    """Run episodes in lockstep (batched policy calls), recording positions, subgoals and frames.

    `camera_frames`: also the sim camera's frames (`Rollout.camera`) at the GIF's steps and the last
    state, and the goal's frame; a camera run's are the frames its policy was given."""
    from tdsg_learning.envs import tasks

    limit = int(max_steps if max_steps is not None else tasks.max_steps(env_name))
    every = max(1, math.ceil(limit / MAX_FRAMES))
    camera = reads_frames(policy, env_name)
    pool, obs = _open_pool(env_name, specs, render)
    goals = np.stack([e.goal_observation() for e in pool])
    goal_frames = np.stack([e.goal_image() for e in pool]) if camera else None
    xy = [[body_xy(e)] for e in pool]
    sub: list[list[np.ndarray]] = [[] for _ in pool]
    frames: list[list[np.ndarray]] = [[] for _ in pool]
    cameras = CameraFrames(pool) if camera_frames else None
    seen_frames: list[list[np.ndarray]] = [[] for _ in pool]
    seen_steps: list[list[int]] = [[] for _ in pool]
    done = np.zeros(len(pool), dtype=bool)
    success = np.zeros(len(pool), dtype=bool)
    for t in range(limit):
        idx = np.flatnonzero(~done)
        if idx.size == 0:
            break
        seen = frame_inputs(pool, idx, goal_frames)  # a camera run: {"image": ..., "goal_image": ...}
        goal_kw = {"goal_image": seen["goal_image"], "image": seen["image"]} if seen else {}  # state: none
        cond = policy.subgoal(obs[idx], goals[idx], **goal_kw)
        state_kw = {"image": seen["image"]} if seen else {}
        actions = np.asarray(policy.act(obs[idx], cond, **state_kw), dtype=np.float64)
        actions = actions.reshape(idx.size, -1)
        s_obs = policy.subgoal_observation(obs[idx], goals[idx])
        for n, j in enumerate(idx):
            if render and t % every == 0:
                frames[j].append(np.asarray(pool[j].render()))
            if cameras is not None and t % every == 0:  # a camera run's own frame: not rendered twice
                seen_frames[j].append(seen["image"][n] if seen else cameras.frame(j))
                seen_steps[j].append(t)
            sub[j].append(
                np.asarray(s_obs[n], dtype=np.float64)[:2] if s_obs is not None else np.full(2, np.nan)
            )
            res = pool[j].step(actions[n])
            obs[j] = res.obs
            xy[j].append(body_xy(pool[j]))
            if res.success:
                done[j], success[j] = True, True
    out = []
    for j, e in enumerate(pool):
        if render:
            frames[j].append(np.asarray(e.render()))
        goal_xy = np.asarray(e.goal_xy, dtype=np.float64)[:2]
        ro = Rollout(
            np.asarray(xy[j]), np.asarray(sub[j]).reshape(-1, 2), goal_xy, bool(success[j]), frames[j]
        )
        if cameras is not None:
            ro.camera = [*seen_frames[j], cameras.frame(j)]  # and the state the episode ended in
            ro.camera_steps = [*seen_steps[j], len(xy[j]) - 1]
            ro.camera_goal = cameras.goal(j)
        out.append(ro)
    _close_pool(pool, cameras)
    return out


def record_rollout(
    policy: Policy, env_name: str, spec: EpisodeSpec, render: bool = False, max_steps: int | None = None
) -> Rollout:
    """One recorded episode (see `record_rollouts`)."""
    return record_rollouts(policy, env_name, [spec], render=render, max_steps=max_steps)[0]
