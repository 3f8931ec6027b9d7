"""The velocity interface of the point mass: a Twist's desired (vx, vy) -> the force action it needs.

PointMaze's action is a force on x and y; a robot base is commanded in velocity
(geometry_msgs/Twist on cmd_vel). `VelocityLoop` closes that gap as a base controller would:
a = clip(gain · (v_des − v), −1, 1), with v_des clipped to ±`max_speed` m/s and v the body's
measured velocity. The sim bridge applies it to /cmd_vel and `tdsg collect --command twist`
to the oracle's desired velocities, so bags of /odom + /cmd_vel and the live loop agree.

The oracle in velocity form: v_des = 10·(w − xy) + N(0, noise²), the same law as the PD
oracle's a = 10·(w − xy) − v + noise once the loop subtracts v (gain 1, no speed limit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tdsg_learning.envs.oracle import KP


@dataclass(frozen=True)
class VelocityLoop:
    """Desired planar velocity -> point-mass force action."""

    max_speed: float = 1.0  # m/s: |v_des| per axis is clipped to this
    gain: float = 5.0  # 1/s: force per m/s of velocity error (the action saturates at ±1)

    def command(self, v_des: np.ndarray) -> np.ndarray:
        """The desired velocity as the loop takes it (clipped to ±max_speed)."""
        return np.clip(np.asarray(v_des, dtype=np.float64)[:2], -self.max_speed, self.max_speed)

    def action(self, obs: np.ndarray, v_des: np.ndarray) -> np.ndarray:
        """The force action for observation `[x, y, vx, vy, ...]` and desired velocity `v_des`."""
        v = np.asarray(obs, dtype=np.float64)[2:4]
        return np.clip(self.gain * (self.command(v_des) - v), -1.0, 1.0)


def oracle_velocity(oracle, obs: np.ndarray, rng: np.random.Generator | None, noise: float) -> np.ndarray:
    """The waypoint oracle's desired velocity 10·(w − xy) (+ Gaussian noise of std `noise`)."""
    w = oracle.waypoint(np.asarray(obs)[:2])
    v = KP * (np.asarray(w, dtype=np.float64) - np.asarray(obs, dtype=np.float64)[:2])
    if noise > 0 and rng is not None:
        v = v + rng.normal(0.0, noise, size=2)
    return v
