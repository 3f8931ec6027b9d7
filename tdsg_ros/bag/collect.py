"""`tdsg collect`: run the waypoint oracle in a maze and record it as a rosbag2 bag.

The bag holds the topics the live sim bridge publishes (DESIGN §3), built by
the same `tdsg_ros.bag.messages` builders, stamped in sim time (log time = header
stamp = step index × dt):

  at each reset:  /tdsg/episode (index), /goal_pose
  at each step:   (/camera/camera_info, /camera/image_raw with `camera`), /clock,
                  /tdsg/observation, /odom (+ /joint_states for legged bodies), then
                  /tdsg/command (the action applied next)

The point mass is driven by the noisy BFS + PD oracle (`envs.oracle`); a legged body (the
AntMaze ant) by BFS waypoints and the trained locomotion expert with torque noise
(`expert.oracle`, `expert=` the expert's directory).
  on arrival:     /goal_pose (the new goal), before the next step's messages

With `command="twist"` the command is a velocity, as a wheeled robot's log has it: /cmd_vel
(geometry_msgs/Twist, the oracle's desired velocity) instead of /tdsg/command, applied through
`tdsg_learning.envs.velocity.VelocityLoop`, the sim bridge's /cmd_vel law; convert such a bag
with config/bag_map_cmd_vel.yaml (/odom + /cmd_vel).

Recipe (DESIGN §4, OGBench): "navigate" starts each trajectory in a random
free cell with a random goal cell and picks a new random goal cell on
arrival; "stitch" uses goals `stitch_distance` BFS steps away. Deterministic
for a seed. A legged body that falls (`expert.arena.maze_fall_rule`: torso below the healthy
height or rolled past horizontal; a hop above it is not a fall) ends its trajectory there, and
the steps it had left become a new trajectory from a fresh start: an ant on its back cannot get
up, and its flailing is not data a goal-reaching policy should learn from. The total number of
steps stays the same. Messages stream to disk chunk by chunk (bounded memory).

Next to metadata.yaml the bag directory gets `tdsg.json` (written first, so it
survives a killed run): env, observation fields, dt and these settings.
"""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_ros import topics as T
from tdsg_ros.bag import messages as M
from tdsg_ros.bag.write import BagWriter

SHAPES = {"navigate": (1000, 1001), "stitch": (5000, 201)}  # trajectories x steps (OGBench)
POINT_NOISE = 0.5  # std of the PD oracle's force noise (OGBench's PointMaze datasets)
COMMANDS = ("array", "twist")


@dataclass
class CollectConfig:
    """Settings of one collection run (all recorded in the bag)."""

    env: str = "pointmaze-medium"  # environment name (tdsg_learning.envs.ENV_NAMES)
    kind: str = "navigate"  # "navigate" or "stitch" (OGBench dataset types)
    steps: int | None = None  # total steps; default trajectories x episode_steps of the kind
    episode_steps: int | None = None  # steps per trajectory; default 1001 navigate, 201 stitch
    noise: float | None = None  # point: std of the action noise (default 0.5); legged: std of the torque
    # noise as a fraction of OGBench's ant torque range (default 0.2, OGBench's; expert.oracle.REFERENCE_GEAR)
    seed: int = 0  # seeds the env, the start/goal choice and the noise
    stitch_distance: int = 4  # BFS cell steps from a stitch goal's start to the goal
    command: str = "array"  # "array": /tdsg/command (force); "twist": /cmd_vel (desired velocity)
    expert: str | None = None  # legged bodies: the locomotion expert's directory (tdsg expert train)
    camera: bool = False  # also record /camera/image_raw (rgb8 Image) and /camera/camera_info per step
    camera_view: str = "follow"  # envs.camera.VIEWS
    camera_size: int = 64  # square frames, pixels

    def resolved(self) -> CollectConfig:
        from tdsg_learning.envs.registry import parse_name
        from tdsg_learning.expert.oracle import DEFAULT_NOISE

        legged = parse_name(self.env)[0] != "point"
        if legged and not self.expert:
            raise ValueError(
                f"collecting {self.env} needs --expert DIR: the ant walks with a trained locomotion "
                "expert (tdsg expert train --env antmaze-medium --out experts/ant)"
            )
        if not legged and self.expert:
            raise ValueError(f"--expert drives legged bodies; {self.env} is the point mass (PD oracle)")
        noise = self.noise if self.noise is not None else (DEFAULT_NOISE if legged else POINT_NOISE)
        if self.kind not in SHAPES:
            raise ValueError(f"--kind must be one of {sorted(SHAPES)}, got {self.kind!r}")
        n_traj, ep = SHAPES[self.kind]
        ep = self.episode_steps if self.episode_steps is not None else ep  # 0 is an error, not the default
        steps = self.steps if self.steps is not None else n_traj * ep
        if ep < 2:
            raise ValueError(f"--episode-steps must be >= 2, got {ep}")
        if steps < 1:
            raise ValueError(f"--steps must be >= 1, got {steps}")
        if not (np.isfinite(noise) and noise >= 0):
            raise ValueError(f"--noise must be a finite value >= 0, got {noise}")
        if self.stitch_distance < 1:
            raise ValueError(f"stitch_distance must be >= 1, got {self.stitch_distance}")
        if self.command not in COMMANDS:
            raise ValueError(f"--command must be one of {COMMANDS}, got {self.command!r}")
        if self.camera:
            from tdsg_learning.envs.camera import CameraConfig

            CameraConfig(self.camera_size, self.camera_size, self.camera_view).check()
        return replace(self, steps=steps, episode_steps=ep, noise=noise)


@dataclass
class CollectResult:
    """What a collection wrote."""

    bag: Path  # the bag directory
    steps: int  # steps recorded
    trajectories: int
    messages: int
    seconds: float
    interrupted: bool  # stopped early by Ctrl-C / SIGTERM (the bag is finalized anyway)
    falls: int = 0  # legged bodies: trajectories ended early by a fall

    @property
    def falls_per_1000(self) -> float:
        return 1000.0 * self.falls / max(self.steps, 1)


def _camera(env, cfg: CollectConfig) -> Callable[[int], list[tuple[str, dict]]]:
    """The camera's messages of the env's state at `t_ns`, as the sim bridge publishes them
    (raw rgb8 Image: zstd chunks make it 4x smaller than PNG and 9x faster to write, docs/cameras.md)."""
    from tdsg_learning.envs.camera import Camera, CameraConfig

    cam = Camera(env, CameraConfig(cfg.camera_size, cfg.camera_size, cfg.camera_view))
    frame = M.BASE_FRAME if cfg.camera_view == "follow" else M.ODOM_FRAME
    size = cfg.camera_size

    def messages(t_ns: int) -> list[tuple[str, dict]]:
        info = M.camera_info(t_ns, frame, size, size, cam.intrinsics())
        return [(T.CAMERA_INFO.name, info), (T.CAMERA_IMAGE.name, M.image(t_ns, frame, cam.render()))]

    return messages


def _goal_cell(
    maze, rng: np.random.Generator, cell: tuple[int, int], kind: str, dist: int
) -> tuple[int, int]:
    """A new goal cell: random other free cell (navigate) or one `dist` BFS steps away (stitch)."""
    free = maze.free_cells()
    if kind == "navigate":
        choices = [c for c in free if c != cell]
    else:
        d = maze.bfs_distances(cell)
        choices = [c for c in free if d[c] == dist]
        if not choices:  # dead ends near a small maze's edge: the farthest cells within reach
            reach = max(int(d[c]) for c in free if 0 < d[c] <= dist)
            choices = [c for c in free if d[c] == reach]
    return choices[int(rng.integers(len(choices)))]


class _Stop:
    """Turn SIGTERM into a clean stop (the bag is then finalized like after Ctrl-C)."""

    def __init__(self) -> None:
        self.flag = False
        self._old = None

    def __enter__(self) -> _Stop:
        try:
            self._old = signal.signal(signal.SIGTERM, self._handle)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def _handle(self, *_: object) -> None:
        self.flag = True

    def __exit__(self, *_: object) -> None:
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)


@dataclass
class _Rollout:
    """What one trajectory's recording needs: the env, its oracle and where messages go."""

    cfg: CollectConfig
    env: Any
    oracle: Any
    cell_rng: np.random.Generator
    write: Callable[[str, Any, int], None]
    camera: Callable[[int], list[tuple[str, dict]]] | None
    on_step: Callable[[int, np.ndarray, np.ndarray], None] | None
    loop: Any = None  # twist: the sim bridge's /cmd_vel law
    recorded: int = 0  # steps written, all trajectories
    partial: int = 0  # steps written of the trajectory under way (0 between trajectories)

    def trajectory(self, e: int, length: int, stop: _Stop) -> tuple[int, bool]:
        """Record trajectory `e` of up to `length` steps: (steps recorded, ended by a fall)."""
        from tdsg_learning.envs.velocity import oracle_velocity

        cfg, env, maze, write = self.cfg, self.env, self.env.maze, self.write
        free = maze.free_cells()
        start = free[int(self.cell_rng.integers(len(free)))]
        goal = _goal_cell(maze, self.cell_rng, start, cfg.kind, cfg.stitch_distance)
        obs = env.reset(start_cell=start, goal_cell=goal)
        env.set_goal_xy(np.array(maze.cell_to_xy(*goal)))
        t_ns = env.sim_time_ns
        write(T.EPISODE.name, M.episode(e), t_ns)
        write(T.GOAL_POSE.name, M.goal_pose(t_ns, env.goal_xy), t_ns)
        fallen = self.oracle.fallen if cfg.expert else None  # legged bodies: the expert's fall rule
        for k in range(length):
            t_ns = env.sim_time_ns
            if self.camera is not None:  # before the observation: a converted row holds this frame
                for topic, content in self.camera(t_ns):
                    write(topic, content, t_ns)
            for topic, content in M.state_messages(env, t_ns):
                write(topic, content, t_ns)
            if self.loop is not None:  # the oracle's velocity on /cmd_vel; the base loop makes the force
                v_des = self.loop.command(oracle_velocity(self.oracle, obs, self.oracle.rng, cfg.noise))
                write(T.CMD_VEL.name, M.twist([v_des[0], v_des[1], 0.0]), t_ns)
                action = self.loop.action(obs, v_des)
            else:
                action = self.oracle.action(obs)
                write(T.COMMAND.name, M.command(action), t_ns)
            if self.on_step is not None:
                self.on_step(e, obs, action)
            res = env.step(action)
            obs = res.obs
            self.recorded += 1
            self.partial += 1
            if res.success:
                here = maze.xy_to_cell(*obs[:2])
                origin = here if maze.is_free(here) else goal
                goal = _goal_cell(maze, self.cell_rng, origin, cfg.kind, cfg.stitch_distance)
                env.set_goal_xy(np.array(maze.cell_to_xy(*goal)))
                t_goal = env.sim_time_ns
                write(T.GOAL_POSE.name, M.goal_pose(t_goal, env.goal_xy), t_goal)
            if stop.flag:
                raise KeyboardInterrupt
            if fallen is not None and fallen(obs) and length - k - 1 >= 2:
                self.partial = 0
                return k + 1, True
        self.partial = 0
        return length, False


def _metadata(cfg: CollectConfig, env: Any, expert: Any, oracle: Any) -> tuple[dict, dict]:
    """(the bag's custom metadata, the tdsg.json sidecar) of a collection."""
    from tdsg_learning.envs import map_runs, registry

    custom = {
        "tdsg.env": cfg.env,
        "tdsg.collector": json.dumps(asdict(cfg), sort_keys=True),
        "tdsg.observation_fields": json.dumps(env.observation_fields),
    }
    sidecar = {
        "env": cfg.env,
        "observation_fields": env.observation_fields,
        "action_fields": [f"a{i}" for i in range(env.act_dim)],
        "dt": env.dt,
        "collector": asdict(cfg),
    }
    if expert is not None:  # which expert walked: its directory and the hash of its weights
        sidecar["expert"] = {"path": str(expert.path), "weights_sha256": expert.weights_sha256()}
        from tdsg_learning.expert.oracle import NOISE_UNIT

        # The dataset's metadata carries the collector dict: the noise's unit and the expert with it.
        sidecar["collector"].update(noise_unit=NOISE_UNIT, action_noise_std=oracle.action_std,
                                    expert_weights_sha256=sidecar["expert"]["weights_sha256"])  # fmt: skip
    if registry.is_map_env(cfg.env):  # which map file (and layout) the bag was recorded in
        sidecar["map"] = map_runs.describe(cfg.env)
        custom["tdsg.map_layout_sha256"] = sidecar["map"]["layout_sha256"]
    return custom, sidecar


def _oracle(env: Any, expert: Any, noise: float, rng: np.random.Generator) -> Any:
    """The waypoint driver: the trained expert for a legged body, the PD oracle for the point mass."""
    if expert is not None:
        from tdsg_learning.expert.oracle import ExpertOracle

        return ExpertOracle(env, expert, noise=noise, rng=rng)
    from tdsg_learning.envs.oracle import WaypointOracle

    return WaypointOracle(env, noise=noise, rng=rng)


def _write_sidecar(out: Path, sidecar: dict) -> None:
    tmp = out / ".tdsg.json.tmp"
    tmp.write_text(json.dumps(sidecar, indent=1, sort_keys=True))
    tmp.replace(out / "tdsg.json")


def collect(
    cfg: CollectConfig,
    out: str | Path,
    progress: bool = False,
    on_step: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
) -> CollectResult:
    """Record `cfg` into the new bag directory `out`.

    `on_step(trajectory, obs, action)` sees every recorded (observation, command) pair,
    e.g. for tests that compare the bag with the rollout.
    """
    from tdsg_learning import envs
    from tdsg_learning.envs import registry
    from tdsg_learning.envs.velocity import VelocityLoop

    cfg = cfg.resolved()
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"bag output {out} exists already; choose a new path or delete it")
    cfg.env = registry.canonical(cfg.env)  # a map's path absolute, as datasets and runs record it
    twist = cfg.command == "twist"
    if twist and cfg.expert:
        raise ValueError(f"--command twist drives the point mass only; {cfg.env} has a legged body")
    expert = None
    if cfg.expert:
        from tdsg_learning.expert.model import Expert

        expert = Expert(cfg.expert)  # errors name the directory; ExpertOracle checks the body
    env = envs.make(cfg.env, seed=cfg.seed)
    cell_seq, noise_seq = np.random.SeedSequence(cfg.seed).spawn(2)
    assert cfg.noise is not None and cfg.steps is not None and cfg.episode_steps is not None
    oracle = _oracle(env, expert, cfg.noise, np.random.default_rng(noise_seq))
    topics = [t.spec for t in T.collected(legged=env.body != "point", twist=twist, camera=cfg.camera)]
    custom, sidecar = _metadata(cfg, env, expert, oracle)
    lengths = [cfg.episode_steps] * (cfg.steps // cfg.episode_steps)
    if cfg.steps % cfg.episode_steps:
        lengths.append(cfg.steps % cfg.episode_steps)

    t0 = time.perf_counter()
    n_traj = falls = 0
    interrupted = False
    bar = None
    with _Stop() as stop, BagWriter(out, topics, custom_data=custom) as bag:
        _write_sidecar(out, sidecar)
        rollout = _Rollout(cfg, env, oracle, np.random.default_rng(cell_seq), bag.write,
                           _camera(env, cfg) if cfg.camera else None, on_step,
                           VelocityLoop() if twist else None)  # fmt: skip
        if progress:
            from tdsg_learning.util import progress as progress_lib

            bar = progress_lib.bar(
                total=cfg.steps, unit="step", desc=f"collect {cfg.env} {cfg.kind}", smoothing=0.05
            )
        try:
            e = 0
            while e < len(lengths):
                steps, fell = rollout.trajectory(e, lengths[e], stop)
                if fell:  # the steps it had left: a new trajectory from a fresh start
                    falls += 1
                    lengths[e : e + 1] = [steps, lengths[e] - steps]
                n_traj += 1
                e += 1
                if bar is not None:
                    bar.update(steps)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if bar is not None:
                bar.close()
            if expert is not None:  # the fall count goes into tdsg.json (and the dataset) once known
                rate = round(1000 * falls / max(rollout.recorded, 1), 3)
                sidecar["collector"].update(falls=falls, falls_per_1000_steps=rate)
                _write_sidecar(out, sidecar)
    env.close()
    seconds = time.perf_counter() - t0
    started = n_traj + (1 if rollout.partial else 0)  # a trajectory cut by Ctrl-C counts as started
    messages = sum(bag.counts.values())
    return CollectResult(out, rollout.recorded, started, messages, seconds, interrupted, falls)
