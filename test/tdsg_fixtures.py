"""Small real maze datasets for the learning tests: the BFS+PD oracle driving gymnasium-robotics PointMaze.

Same recipe as the collector (DESIGN §4, "navigate"): random free start cell,
noisy PD toward the next BFS cell, a new random goal cell on arrival; only
fewer and shorter trajectories, so a test can make one in about a second.
"""

from __future__ import annotations

import numpy as np

from tdsg_learning.data.dataset import Dataset


def maze_dataset(
    env_name: str = "pointmaze-umaze",
    trajectories: int = 20,
    steps: int = 200,
    noise: float = 0.5,
    seed: int = 0,
) -> Dataset:
    from tdsg_learning import envs
    from tdsg_learning.envs.oracle import WaypointOracle

    env = envs.make(env_name, seed=seed)
    rng = np.random.default_rng(seed)
    oracle = WaypointOracle(env, noise=noise, rng=rng)
    free = env.maze.free_cells()
    obs_l, act_l, term_l = [], [], []
    for _ in range(trajectories):
        obs = env.reset()
        for t in range(steps):
            a = oracle.action(obs)
            obs_l.append(obs.astype(np.float32))
            act_l.append(a.astype(np.float32))
            term_l.append(1.0 if t == steps - 1 else 0.0)
            res = env.step(a)
            obs = res.obs
            if res.success:
                cell = free[int(rng.integers(len(free)))]
                env.set_goal_xy(np.array(env.maze.cell_to_xy(*cell)))
    env.close()
    return Dataset(
        np.stack(obs_l),
        np.stack(act_l),
        np.asarray(term_l, dtype=np.float32),
        {"env": env_name, "observation_fields": list(env.observation_fields)},
    )
