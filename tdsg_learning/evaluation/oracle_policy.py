"""The noise-free waypoint oracle behind the Policy API: the evaluator's reference upper bound."""

from __future__ import annotations

import numpy as np


class OraclePolicy:
    """The noise-free BFS + PD waypoint controller behind the Policy API: a reference upper bound.

    It sees the goal only through the goal observation, like a learned
    policy (its conditioning vector is the goal itself), so it runs through
    the same evaluator code path. Point mazes only.
    """

    method = "oracle"
    anchor_observations = None

    def __init__(self, env_name: str) -> None:
        from types import SimpleNamespace

        from tdsg_learning import envs
        from tdsg_learning.envs.oracle import WaypointOracle

        env = envs.make(env_name)
        if env.body != "point":
            raise ValueError(f"OraclePolicy drives the point mass only, not {env_name}")
        self.env_name = env_name
        self.obs_dim = env.obs_dim
        self.act_dim = env.act_dim
        self.cond_dim = env.obs_dim
        # The oracle reads the goal from an env-like view; act() points it at each row's goal.
        self._view = SimpleNamespace(body="point", name=env_name, maze=env.maze, goal_xy=np.zeros(2))
        self._oracle = WaypointOracle(self._view, noise=0.0)
        env.close()

    def subgoal(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.asarray(goal, dtype=np.float64).copy()

    def act(self, obs: np.ndarray, cond: np.ndarray) -> np.ndarray:
        obs, cond = np.asarray(obs, dtype=np.float64), np.asarray(cond, dtype=np.float64)
        if obs.ndim == 1:
            return self.act(obs[None], cond[None])[0]
        out = np.empty((obs.shape[0], self.act_dim))
        for i in range(obs.shape[0]):
            self._view.goal_xy = cond[i, :2]
            out[i] = self._oracle.clean_action(obs[i])
        return out

    def __call__(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return self.act(obs, self.subgoal(obs, goal))

    def subgoal_observation(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The waypoint (next cell centre) the controller steers to, as an observation [x, y, 0, 0]."""
        obs, goal = np.asarray(obs, dtype=np.float64), np.asarray(goal, dtype=np.float64)
        if obs.ndim == 2:
            return np.stack([self.subgoal_observation(o, g) for o, g in zip(obs, goal, strict=True)])
        self._view.goal_xy = goal[:2]
        out = np.zeros(self.obs_dim)
        out[:2] = self._oracle.waypoint(obs[:2])
        return out
