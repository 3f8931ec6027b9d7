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


def saved_maze_dataset(path, env_name: str = "pointmaze-umaze", trajectories: int = 20, steps: int = 200,
                       seed: int = 1):  # fmt: skip
    """`maze_dataset` written to `path` (.npz) with `dataset.save`; returns the path."""
    from tdsg_learning.data import dataset

    ds = maze_dataset(env_name, trajectories=trajectories, steps=steps, seed=seed)
    dataset.save(Dataset(ds.observations, ds.actions, ds.terminals, ds.metadata), path)
    return path


def sequential_alg2(h: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Alg. 2 line by line: one state at a time against every anchor so far, then one cluster at a time.

    The reference the fast `anchors.select` is checked against (test_anchors, benchmarks/anchors.py).
    """
    H = h.astype(np.float64)
    anchors = [0]
    assignment = np.zeros(len(H), np.int64)
    for i in range(1, len(H)):
        d = np.linalg.norm(H[anchors] - H[i], axis=1)
        k = int(np.argmin(d))
        if d[k] > delta:
            assignment[i] = len(anchors)
            anchors.append(i)
        else:
            assignment[i] = k
    center = np.mean(h, axis=0, dtype=np.float64)
    with np.errstate(divide="ignore"):
        weight = 1.0 / np.linalg.norm(H - center, axis=1)
    members = np.argsort(assignment, kind="stable")
    bounds = np.searchsorted(assignment[members], np.arange(len(anchors) + 1))
    final = []
    for j in range(len(anchors)):
        mem = members[bounds[j] : bounds[j + 1]]
        if np.isinf(weight[mem]).any():
            mu = center
        else:
            num, den = np.zeros(H.shape[1]), 0.0
            for i in mem:
                num = num + weight[i] * H[i]
                den = den + weight[i]
            mu = num / den
        final.append(mem[int(np.argmin(np.linalg.norm(H[mem] - mu, axis=1)))])
    return np.asarray(anchors), assignment, np.asarray(final)
