"""The training world: the AntMaze ant on an open floor, stepped with MuJoCo directly.

gymnasium-robotics' AntMaze builds its body from gymnasium's `assets/ant.xml` (RK4, timestep
0.01 s, 8 motors of gear 150 with ctrlrange [-1, 1]) and steps it 5 times per action (dt 0.05 s);
the maze only adds wall boxes. The arena loads that same file without walls (the floor is an
infinite plane for collisions), so the expert learns on the body it will drive, with no walls in
the way of a commanded direction, and at ~3x the speed of the gymnasium wrapper stack.
A test checks that the arena and `envs.make("antmaze-medium")` produce the same observations
for the same state and actions.

Episodes follow OGBench's expert recipe: a new uniformly random direction every so often
(`direction_every_min`..`direction_every` steps), `episode_steps` steps at most, ended early when
the torso leaves the healthy height range (gymnasium's Ant rule) or rolls past horizontal
(`healthy_up_min`): it has fallen.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass

import numpy as np

FRAME_SKIP = 5  # MuJoCo steps per action, as gymnasium's AntEnv (dt = 5 × 0.01 s)


@dataclass
class ArenaConfig:
    """Episodes and reward of the training arena (every field is JSON-able)."""

    episode_steps: int = 1000  # steps before a time-limit reset (gymnasium Ant's limit)
    direction_every: int = 100  # most steps between new random directions (OGBench's expert: 100)
    # Fewest steps between new directions: each interval is uniform in [this, direction_every].
    # A maze turns the command every cell (~30 steps at 2.5 m/s), and an expert trained on a turn
    # every 100 steps fell 2.4x as often in the open when turned every 30 (1.3 vs 0.54 falls per
    # 1000 steps). None: exactly every direction_every steps (what runs written before this field
    # trained with).
    direction_every_min: int | None = 20
    reset_noise: float = 0.1  # uniform qpos / Gaussian qvel noise at reset (gymnasium Ant's 0.1)
    random_yaw: bool = True  # start facing a random heading (the features do not see it anyway)
    # Reward = velocity along the direction + alive bonus - ctrl_cost · Σa², gymnasium Ant's terms.
    # The alive bonus is what keeps a falling episode from being the cheap way out of the control
    # cost; the control cost keeps the gait smooth enough to survive action noise in collection.
    healthy_reward: float = 1.0  # per step while healthy (height in range and upright, is_healthy)
    # Velocity along the direction is rewarded up to this (m/s). Uncapped, SAC kept trading
    # stability for speed: 2.2 -> 3.5 m/s from 220k to 300k steps while falls per 500-step
    # episode rose 0.33 -> 0.6, and in a maze every fall is a failed episode. None: uncapped
    # (what runs written before this field trained with).
    speed_reward_cap: float | None = 1.5
    ctrl_cost: float = 0.5  # weight of Σ a² (gymnasium Ant's 0.5)
    healthy_z_min: float = 0.2  # torso below this: fallen (episode ends, a true terminal)
    healthy_z_max: float = 1.0  # above this: jumped / flipped (episode ends)
    # The torso's up axis (its world z component) below this: rolled past horizontal, a true end.
    # Gymnasium's height rule alone misses an ant lying on its back (torso z ~0.3, in range): a
    # 220k-step expert flipped that way in its maze suite failures and was never penalised for it.
    # None: the height rule only (what runs written before this field trained with).
    healthy_up_min: float | None = 0.0
    # Gaussian noise on the torques the arena applies (the policy's action is what the buffer
    # keeps: the noise is part of the world), in the collector's unit (`--noise`, a fraction of
    # OGBench's ant torque range, `oracle.REFERENCE_GEAR`). The collector adds such noise;
    # experts/ant, trained without it, falls 0.59 / 0.90 times per 1000 collection steps at
    # --noise 0.2 / 1.0, experts/ant-robust (torque_noise 0.5) 0.39 / 0.70
    # (docs/results/antmaze-expert/robust). 0: none (what runs before this field trained with).
    torque_noise: float = 0.0


def maze_fall_rule() -> ArenaConfig:
    """What counts as fallen in a maze: the collector's cuts and the evaluation's falls. The arena's
    rule without its upper height bound: a hop crosses that for a moment and lands (experts/ant,
    30,000 steps of collection driving at the default noise: 11 of 24 crossings stood up again),
    and a hop that does not land upright rolls over, which the up-axis rule catches."""
    return ArenaConfig(healthy_z_max=math.inf)


def ant_xml_path() -> str:
    """gymnasium's ant.xml, the file gymnasium-robotics' AntMaze builds its body from."""
    from gymnasium.envs.mujoco import ant_v4

    return os.path.join(os.path.dirname(sys.modules[ant_v4.__name__].__file__), "assets", "ant.xml")


def up_z(quat: np.ndarray) -> float:
    """World z component of the torso's up axis for orientation (w, x, y, z): 1 upright, -1 on its back."""
    _, x, y, _ = quat
    return float(1.0 - 2.0 * (x * x + y * y))


def is_healthy(qpos: np.ndarray, cfg: ArenaConfig) -> bool:
    """Torso height in [healthy_z_min, healthy_z_max], upright enough, and a finite state."""
    if not np.isfinite(qpos).all() or not cfg.healthy_z_min <= qpos[2] <= cfg.healthy_z_max:
        return False
    return cfg.healthy_up_min is None or up_z(qpos[3:7]) >= cfg.healthy_up_min


def reward(
    xy_velocity: np.ndarray, direction: np.ndarray, action: np.ndarray, healthy: bool, cfg: ArenaConfig
) -> float:
    """One step's reward (see `ArenaConfig`)."""
    along = float(np.dot(xy_velocity, direction))
    if cfg.speed_reward_cap is not None:
        along = min(along, cfg.speed_reward_cap)
    return (
        along
        + (cfg.healthy_reward if healthy else 0.0)
        - cfg.ctrl_cost * float(np.dot(action, action))
    )


class AntArena:
    """The ant alone on a plane; observations in AntMaze's 29-dim layout (qpos then qvel)."""

    def __init__(self, cfg: ArenaConfig | None = None) -> None:
        import mujoco

        self._mujoco = mujoco
        self.cfg = cfg or ArenaConfig()
        self.model = mujoco.MjModel.from_xml_path(ant_xml_path())
        self.data = mujoco.MjData(self.model)
        self.init_qpos = self.model.qpos0.copy()  # standing at z 0.75, identity orientation
        self.init_qpos[2] = 0.75
        self.dt = float(self.model.opt.timestep) * FRAME_SKIP
        self._spec = mujoco.mjtState.mjSTATE_INTEGRATION  # everything mj_step reads, warm start too
        self.direction = np.array([1.0, 0.0])
        self.t = 0  # steps in this episode
        self.turn_at = self.cfg.direction_every  # the step of the next new direction

    # -- episodes ------------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator) -> np.ndarray:
        mj, m, d = self._mujoco, self.model, self.data
        mj.mj_resetData(m, d)
        n = self.cfg.reset_noise
        qpos = self.init_qpos + rng.uniform(-n, n, size=m.nq)
        qpos[:2] = 0.0  # position is irrelevant on an open plane; keep numbers small
        if self.cfg.random_yaw:
            yaw = rng.uniform(-math.pi, math.pi)
            qpos[3:7] = _quat_mul(np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]), qpos[3:7])
        qpos[3:7] /= np.linalg.norm(qpos[3:7])
        d.qpos[:] = qpos
        d.qvel[:] = n * rng.standard_normal(m.nv)
        mj.mj_forward(m, d)
        self.t = 0
        self.new_direction(rng)
        return self.observation()

    def new_direction(self, rng: np.random.Generator) -> None:
        angle = rng.uniform(-math.pi, math.pi)
        self.direction = np.array([math.cos(angle), math.sin(angle)])
        lo, hi = self.cfg.direction_every_min, self.cfg.direction_every
        # Drawn only when intervals vary, so a run from before the field replays its random stream.
        self.turn_at = self.t + (hi if lo is None else int(rng.integers(lo, hi + 1)))

    def observation(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel])

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        """Apply `action` for dt -> (observation, reward, terminal, time_limit)."""
        d = self.data
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        xy_before = d.qpos[:2].copy()
        d.ctrl[:] = a
        self._mujoco.mj_step(self.model, d, nstep=FRAME_SKIP)
        self.t += 1
        xy_velocity = (d.qpos[:2] - xy_before) / self.dt
        healthy = is_healthy(d.qpos, self.cfg)
        r = reward(xy_velocity, self.direction, a, healthy, self.cfg)
        return self.observation(), r, not healthy, self.t >= self.cfg.episode_steps

    def due_new_direction(self) -> bool:
        return self.t > 0 and self.t >= self.turn_at

    # -- exact resume --------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Everything the next steps depend on: MuJoCo's integration state, direction, next turn, step.

        (Without `direction_every_min` the next turn follows from the step and is not stored: the
        layout of checkpoints written before that field.)"""
        mj = self._mujoco
        s = np.empty(mj.mj_stateSize(self.model, self._spec))
        mj.mj_getState(self.model, self.data, s, self._spec)
        turn = [] if self.cfg.direction_every_min is None else [float(self.turn_at)]
        return np.concatenate([s, self.direction, turn, [float(self.t)]])

    def set_state(self, state: np.ndarray) -> None:
        mj = self._mujoco
        s = np.asarray(state, dtype=np.float64)
        n = mj.mj_stateSize(self.model, self._spec)
        extra = 3 if self.cfg.direction_every_min is None else 4
        if s.shape != (n + extra,):
            raise ValueError(f"arena state has {s.size} numbers, expected {n + extra} for this ArenaConfig")
        mj.mj_setState(self.model, self.data, s[:n].copy(), self._spec)
        mj.mj_forward(self.model, self.data)
        self.direction = s[n : n + 2].copy()
        self.t = int(s[-1])
        every = self.cfg.direction_every
        # Old layout: checkpoints fall between steps, before the turn check of step t.
        self.turn_at = int(s[n + 2]) if extra == 4 else max(1, -(-self.t // every)) * every


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (w, x, y, z)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )
