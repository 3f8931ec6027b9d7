"""Named maze environments on gymnasium-robotics' PointMaze / AntMaze classes.

`make("pointmaze-medium")` returns a `MazeEnv`: a thin, fast adapter that owns
one gymnasium-robotics env (no wrapper stack: collection needs > 4,000 steps/s).
`make("visual-pointmaze-medium")` returns a `VisualMazeEnv`: the same maze with a camera
(`envs.camera`), giving images, goal images and (ant) proprioception.

Observations (float64):
- PointMaze: `[x, y, vx, vy]` (gymnasium-robotics' own `observation`).
- AntMaze: 29 numbers as in D4RL / Minari: `qpos` (15: x, y, z, quaternion
  w x y z, 8 joint angles) then `qvel` (14: linear xyz, angular xyz, 8 joint
  rates), i.e. gymnasium-robotics' `achieved_goal` followed by its `observation`.

Goal observation (`goal_observation()`), same length as an observation:
- PointMaze: `[gx, gy, 0, 0]` (the goal position at rest).
- AntMaze: `[gx, gy]` + the ant's initial standing pose `init_qpos[2:]`
  (z 0.75, identity quaternion, zero joint angles) + 14 zero velocities.

Episodes are continuing tasks (gymnasium-robotics `continuing_task=True`,
`reset_target=False`): reaching the goal sets `success` but neither ends the
episode nor moves the goal; callers decide (evaluation stops, the collector
picks a new goal).
"""

from __future__ import annotations

import contextlib
import io
import os
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tdsg_learning.envs.camera import Camera, CameraConfig
from tdsg_learning.envs.maze import Cell, MazeGeometry
from tdsg_learning.envs.registry import is_visual, maze_geometry, parse_name
from tdsg_learning.envs.tasks import max_steps

_ANT_JOINTS = ("hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3", "hip_4", "ankle_4")
POINT_FIELDS: list[str] = ["x", "y", "vx", "vy"]
ANT_FIELDS: list[str] = (
    ["x", "y", "z", "qw", "qx", "qy", "qz"]
    + [f"{j}.pos" for j in _ANT_JOINTS]
    + ["vx", "vy", "vz", "wx", "wy", "wz"]
    + [f"{j}.vel" for j in _ANT_JOINTS]
)


@dataclass
class StepResult:
    """What one `MazeEnv.step` returns."""

    obs: np.ndarray  # float64 observation after the step
    success: bool  # gymnasium-robotics' success signal: distance to the goal <= 0.45
    info: dict[str, Any] = field(default_factory=dict)  # gymnasium-robotics' info dict


def _quat_rotate_inverse(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate world vector v into the body frame of unit quaternion q (w, x, y, z)."""
    w, u = q_wxyz[0], -q_wxyz[1:4]
    return 2.0 * np.dot(u, v) * u + (w * w - np.dot(u, u)) * v + 2.0 * w * np.cross(u, v)


def simulator_class(body: str) -> type:
    """The gymnasium-robotics env class for a body ("point" or "ant"), imported on first use.

    Nodes call this before rclpy.init: importing MuJoCo takes seconds, and a SIGINT that lands
    inside its C initialisation surfaces as an ImportError instead of a KeyboardInterrupt."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    # gymnasium_robotics prints an unrelated Adroit notice to stderr on import: keep it quiet.
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        if body == "point":
            from gymnasium_robotics.envs.maze.point_maze import PointMazeEnv as cls
        else:
            from gymnasium_robotics.envs.maze.ant_maze_v4 import AntMazeEnv as cls
    return cls


def _read_text(path: str | None) -> str | None:
    """The text of the file at `path`, or None when there is none to read."""
    if not path:
        return None
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except OSError:
        return None


def _remove_model_file(path: str | None) -> None:
    """Delete the maze model gymnasium-robotics wrote for this env, once MuJoCo has parsed it.

    Its v4 mazes (point and ant) write every model to a new /tmp/ant_maze<time>.xml and never
    delete it: the benchmarks, which make thousands of envs, left thousands of files. Only such
    uniquely named files go; a shared fixed name may be another process's model being loaded."""
    if not path:
        return
    name = os.path.basename(path)
    if name.startswith("ant_maze") and name != "ant_maze.xml" and name.endswith(".xml"):
        with contextlib.suppress(OSError):
            os.remove(path)


class MazeEnv:
    """One named maze environment (see the module docstring for observation layouts)."""

    def __init__(self, name: str, seed: int | None = None, render_mode: str | None = None) -> None:
        body, _ = parse_name(name)
        _Env = simulator_class(body)
        self.name = name
        self.body = body  # "point" or "ant"
        self.maze: MazeGeometry = maze_geometry(name)  # a named maze or a map file's (envs.maps)
        self._env = _Env(
            maze_map=[list(r) for r in self.maze.maze_map],
            render_mode=render_mode,
            continuing_task=True,
            reset_target=False,
        )
        self._mj = self._env.point_env if body == "point" else self._env.ant_env
        xml_path = getattr(self._env, "tmp_xml_file_path", None)
        # Kept for the camera (envs.camera), which renders this model plus floor tiles; the
        # file itself goes at once (see _remove_model_file).
        self.model_xml: str | None = _read_text(xml_path)
        _remove_model_file(xml_path)
        self.observation_fields: list[str] = list(POINT_FIELDS if body == "point" else ANT_FIELDS)
        self.obs_dim = len(self.observation_fields)
        self.act_dim = int(self._env.action_space.shape[0])
        self.action_low = np.asarray(self._env.action_space.low, dtype=np.float64)
        self.action_high = np.asarray(self._env.action_space.high, dtype=np.float64)
        self.dt = float(self._mj.dt)  # seconds of sim time per step: 0.01 point, 0.05 ant
        # Torque (force) per unit of action of the strongest motor: 150 N·m on gymnasium's Ant.
        self.actuator_gear = float(np.max(self._mj.model.actuator_gear[:, 0]))
        self.max_episode_steps = max_steps(name)
        self._pending_seed = seed  # applied on the first reset that is given no seed
        # The point's step is cheap enough that gymnasium's wrappers dominate it; see _point_step.
        self._fast_point = body == "point" and render_mode != "human"
        self._steps = 0  # steps since make: the sim clock in units of dt (exact, no float drift)
        self._dt_ns = int(round(self.dt * 1e9))
        self._obs: np.ndarray | None = None

    # -- episode control -------------------------------------------------------------------------
    def reset(
        self, start_cell: Cell | None = None, goal_cell: Cell | None = None, seed: int | None = None
    ) -> np.ndarray:
        """Start an episode in `start_cell` heading for `goal_cell` (random free cells when None).

        gymnasium-robotics adds uniform noise of +-0.25 cell to both positions, and keeps a
        random start away from the goal. `seed` reseeds the env's generator.
        """
        if seed is None and self._pending_seed is not None:
            seed = self._pending_seed
        self._pending_seed = None
        options = {
            "reset_cell": None if start_cell is None else np.array(self._free(start_cell, "start_cell")),
            "goal_cell": None if goal_cell is None else np.array(self._free(goal_cell, "goal_cell")),
        }
        obs_dict, _ = self._env.reset(seed=seed, options=options)
        self._obs = self._flatten(obs_dict)
        return self._obs.copy()

    def _free(self, cell: Cell, what: str) -> tuple[int, int]:
        cell = (int(cell[0]), int(cell[1]))
        if not self.maze.is_free(cell):
            raise ValueError(f"{what} {cell} is a wall or outside the {self.name} map")
        return cell

    def _flatten(self, obs_dict: dict[str, np.ndarray]) -> np.ndarray:
        if self.body == "point":
            return obs_dict["observation"]
        return np.concatenate([obs_dict["achieved_goal"], obs_dict["observation"]])

    def step(self, action: np.ndarray) -> StepResult:
        """Apply `action` (clipped to the action space) for one step of `dt` seconds."""
        if self._obs is None:
            raise RuntimeError(f"{self.name}: call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(self.act_dim)
        a = np.minimum(np.maximum(a, self.action_low), self.action_high)  # np.clip, minus its overhead
        if self._fast_point:
            return self._point_step(a)
        obs_dict, _, _, _, info = self._env.step(a)
        self._steps += 1
        self._obs = self._flatten(obs_dict)
        return StepResult(self._obs.copy(), bool(info["success"]), info)

    def _point_step(self, a: np.ndarray) -> StepResult:
        """gymnasium-robotics' PointMaze step without its wrapper overhead, operation for operation.

        PointEnv.step: clip the action to [-1, 1], clip qvel to [-5, 5] and mj_forward
        (its `set_state`), set ctrl, mj_step × frame_skip, mj_rnePostConstraint; PointMazeEnv:
        success = ‖xy − goal‖ ≤ 0.45 (its reward/termination values are unused here). A test
        checks that observations and success match the wrapper's bit for bit.
        """
        import mujoco

        mj = self._mj
        data, model = mj.data, mj.model
        data.qvel[:] = np.clip(data.qvel, -5.0, 5.0)
        mujoco.mj_forward(model, data)
        data.ctrl[:] = np.clip(a, -1.0, 1.0)
        mujoco.mj_step(model, data, nstep=mj.frame_skip)
        mujoco.mj_rnePostConstraint(model, data)
        obs = np.concatenate([data.qpos, data.qvel])
        success = bool(np.linalg.norm(obs[:2] - self._env.goal) <= 0.45)
        self._steps += 1
        self._obs = obs
        return StepResult(obs.copy(), success, {"success": success})

    # -- goal ------------------------------------------------------------------------------------
    @property
    def goal_xy(self) -> np.ndarray:
        return np.array(self._env.goal, dtype=np.float64)

    def set_goal_xy(self, xy: np.ndarray) -> None:
        """Move the goal (and its marker) without resetting the body."""
        self._env.goal = np.asarray(xy, dtype=np.float64).reshape(2).copy()
        self._env.update_target_site_pos()

    def goal_observation(self) -> np.ndarray:
        """The observation that stands for the current goal (layouts in the module docstring)."""
        g = np.zeros(self.obs_dim)
        g[:2] = self.goal_xy
        if self.body == "ant":
            g[2:15] = self._mj.init_qpos[2:15]
        return g

    # -- body state for the ROS messages ---------------------------------------------------------
    @property
    def observation(self) -> np.ndarray:
        """The latest observation (a copy)."""
        if self._obs is None:
            raise RuntimeError(f"{self.name}: call reset() first")
        return self._obs.copy()

    def body_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position xyz in the world/odom frame, orientation quaternion x y z w)."""
        qpos = self._mj.data.qpos
        if self.body == "point":
            return np.array([qpos[0], qpos[1], 0.0]), np.array([0.0, 0.0, 0.0, 1.0])
        w, x, y, z = qpos[3:7]
        return np.array(qpos[0:3], dtype=np.float64), np.array([x, y, z, w], dtype=np.float64)

    def body_twist(self) -> tuple[np.ndarray, np.ndarray]:
        """(linear, angular) velocity in the body frame (`base_link`, as nav_msgs/Odometry wants).

        The point never rotates, so its body frame is the world frame: linear = (vx, vy, 0).
        """
        qvel = self._mj.data.qvel
        if self.body == "point":
            return np.array([qvel[0], qvel[1], 0.0]), np.zeros(3)
        q = np.asarray(self._mj.data.qpos[3:7], dtype=np.float64)
        # MuJoCo's free joint: linear velocity in the world frame, angular in the body frame.
        return _quat_rotate_inverse(q, np.asarray(qvel[0:3])), np.array(qvel[3:6], dtype=np.float64)

    def joint_state(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        """(joint names, positions, velocities) of the legs; empty for the point."""
        if self.body == "point":
            return [], np.zeros(0), np.zeros(0)
        return list(_ANT_JOINTS), np.array(self._mj.data.qpos[7:15]), np.array(self._mj.data.qvel[6:14])

    def qpos(self) -> np.ndarray:
        """The simulator's generalized positions now (a copy): what a camera needs to draw the body."""
        return np.array(self._mj.data.qpos, dtype=np.float64)

    def goal_qpos(self) -> np.ndarray:
        """Generalized positions of the body standing at the goal (the goal observation's pose)."""
        q = np.array(self._mj.init_qpos, dtype=np.float64)
        q[:2] = self.goal_xy
        return q

    @property
    def sim_time(self) -> float:
        """Seconds of simulated time since `make`, monotonic across resets (drives /clock)."""
        return self._steps * self._dt_ns / 1e9

    @property
    def sim_time_ns(self) -> int:
        """`sim_time` in integer nanoseconds (steps × dt), for message stamps."""
        return self._steps * self._dt_ns

    def render(self) -> np.ndarray:
        """An RGB frame (requires render_mode='rgb_array')."""
        return self._env.render()

    def close(self) -> None:
        self._env.close()


ANT_PROPRIO = slice(2, None)  # the ant's observation without x, y


class VisualMazeEnv(MazeEnv):
    """A camera env (`visual-pointmaze-medium`, ...; `registry.VISUAL_ENV_NAMES`).

    A `VisualMazeEnv` is the state env of the same maze (same dynamics, suites, random pairs, success
    rule and step limit: everything keyed on the name sees the maze after `visual-`) plus a
    `Camera` (64x64 follow view by default, as OGBench's visual mazes). What a policy gets:

    - `image()`: uint8 [64, 64, 3] frame of the current state;
    - `proprio()`: the state features an image does not show. None for the point (its image is
      its whole observation); for the ant the 27 numbers after x, y (height, orientation, joint angles,
      velocities), as the paper's visual-antmaze keeps them;
    - `goal_image()` / `goal_proprio()`: the same at the goal state (`goal_qpos`: the body standing at
      the goal), rendered, not taken from a dataset.

    `observation` (the float state) stays available for success checks, BFS oracles and diagnosis.
    """

    def __init__(
        self,
        name: str,
        seed: int | None = None,
        render_mode: str | None = None,
        camera: CameraConfig | None = None,
    ) -> None:
        if not is_visual(name):
            raise ValueError(f"{name!r} is not a visual env (expected one of the visual-* names)")
        super().__init__(name, seed=seed, render_mode=render_mode)
        self.camera = Camera(self, camera or CameraConfig())
        self.image_shape: tuple[int, int, int] = self.camera.shape
        self.proprio_fields: list[str] = [] if self.body == "point" else self.observation_fields[ANT_PROPRIO]

    def image(self) -> np.ndarray:
        """The camera frame of the current state."""
        return self.camera.render()

    def goal_image(self) -> np.ndarray:
        """The camera frame of the body standing at the goal."""
        return self.camera.render_goal()

    def proprio(self) -> np.ndarray | None:
        """The features beside the image (None for the point)."""
        return None if self.body == "point" else self.observation[ANT_PROPRIO]

    def goal_proprio(self) -> np.ndarray | None:
        """The goal observation's features beside the goal image (None for the point)."""
        return None if self.body == "point" else self.goal_observation()[ANT_PROPRIO]

    def close(self) -> None:
        self.camera.close()
        super().close()


def make(name: str, seed: int | None = None, render_mode: str | None = None) -> MazeEnv:
    """Build one of `ENV_NAMES` (a `visual-*` name: a `VisualMazeEnv`); `seed` seeds the first reset."""
    if is_visual(name):
        return VisualMazeEnv(name, seed=seed, render_mode=render_mode)
    return MazeEnv(name, seed=seed, render_mode=render_mode)
