"""The whole TDSG pipeline on real maze data, then the trained policy driving the real MuJoCo env.

Slow tests (minutes on 2 cores): `pytest -m slow test/learning/test_tdsg_e2e.py`.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
import torch
from tdsg_fixtures import maze_dataset

from tdsg_learning import agents, envs
from tdsg_learning.agents import tdsg
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import trainer

torch.set_num_threads(1)


def _rank(x: np.ndarray) -> np.ndarray:
    """Ranks with ties averaged (Spearman's convention)."""
    vals, inv = np.unique(x, return_inverse=True)
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x))
    return (np.bincount(inv, r) / np.bincount(inv))[inv]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(_rank(a), _rank(b))[0, 1])


class FineGridBFS:
    """Shortest-path step distances through the free space: BFS on a k×k subdivision of every cell."""

    def __init__(self, maze, k: int = 4) -> None:
        self.maze, self.k = maze, k
        free = np.array([[maze.is_free((r, c)) for c in range(maze.cols)] for r in range(maze.rows)])
        self.free = np.kron(free, np.ones((k, k), dtype=bool))
        self.cache: dict[tuple[int, int], np.ndarray] = {}

    def cell(self, xy) -> tuple[int, int]:
        r, c = self.maze.xy_to_cell(float(xy[0]), float(xy[1]))
        x0, y0 = self.maze.cell_to_xy(r, c)
        k = self.k
        fc = int(np.clip(np.floor((xy[0] - x0 + 0.5) * k), 0, k - 1))  # x grows with the column
        fr = int(np.clip(np.floor((y0 - xy[1] + 0.5) * k), 0, k - 1))  # y shrinks with the row
        return r * k + fr, c * k + fc

    def distances_from(self, src: tuple[int, int]) -> np.ndarray:
        if src not in self.cache:
            d = np.full(self.free.shape, -1)
            d[src] = 0
            q = deque([src])
            while q:
                a = q.popleft()
                for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    b = (a[0] + dr, a[1] + dc)
                    if 0 <= b[0] < d.shape[0] and 0 <= b[1] < d.shape[1] and self.free[b] and d[b] < 0:
                        d[b] = d[a] + 1
                        q.append(b)
            self.cache[src] = d
        return self.cache[src]

    def __call__(self, xy_a, xy_b) -> int:
        return int(self.distances_from(self.cell(xy_b))[self.cell(xy_a)])


def test_fine_grid_bfs_reference():
    maze = envs.make("pointmaze-umaze").maze
    bfs = FineGridBFS(maze, k=4)
    # Along the top: cell centre (1,1) → (1,3) is 2 cells = 8 fine steps. (1,1) → (3,1) goes round the
    # wall hugging its inner corner: 6 fine steps right (first fine column of cell (1,3)), 8 down, 6 left.
    a, b, c = (maze.cell_to_xy(*rc) for rc in ((1, 1), (1, 3), (3, 1)))
    assert bfs(a, b) == 8
    assert bfs(a, c) == 20
    assert bfs(a, a) == 0


@pytest.mark.slow
def test_psi_rank_correlates_with_bfs_distance():
    """‖ψ(s) − ψ(g)‖ vs the BFS shortest-path distance, s a dataset state and g a goal at rest.

    Goals are given at rest (`[gx, gy, 0, 0]`, DESIGN §4), which is also what makes a position-only
    BFS the right reference: the point moves at ~5 units/s, so between two *moving* states the true
    temporal distance depends on both velocities, which no BFS over positions sees. (For the record,
    on pointmaze-medium at the cpu preset: 0.96 with goals at rest, 0.90 between dataset states.)
    """
    env_name = "pointmaze-umaze"
    data_obj = maze_dataset(env_name, trajectories=40, steps=300, seed=0)
    cfg = tdsg.config_for("tiny", env_name, hidden=(128, 128), batch_size=256, psi_steps=16000)
    torch.manual_seed(0)
    data = GCDataset(data_obj.observations, data_obj.actions, data_obj.terminals, seed=0)
    nets = tdsg.build_networks(cfg, data.obs_dim, data.act_dim)
    psi_stage = tdsg.stages(cfg, data, nets)[0]
    for _ in range(cfg.psi_steps):
        psi_stage.update(psi_stage.sample())
    psi0 = nets["psi"].member(0)
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, data.size, 2000), rng.integers(0, data.size, 2000)
    goals = data.observations[j].clone()
    goals[:, 2:] = 0.0  # the goal observation: the goal position at rest
    with torch.no_grad():
        pred = (psi0(data.observations[i]) - psi0(goals)).norm(dim=1).numpy()
    bfs = FineGridBFS(envs.make(env_name).maze)
    obs = data_obj.observations
    true = np.array([bfs(obs[a], obs[b]) for a, b in zip(i, j, strict=True)])
    rho = spearman(true, pred)
    assert rho >= 0.9, rho


def _rollout(pol, env, start, goal, steps, seed):
    obs = env.reset(start_cell=start, goal_cell=goal, seed=seed)
    g = env.goal_observation()
    for _ in range(steps):
        res = env.step(np.asarray(pol(obs, g), dtype=np.float64))
        obs = res.obs
        if res.success:
            return True
    return False


@pytest.mark.slow
def test_pipeline_policy_reaches_a_nearby_goal(tmp_path):
    env_name = "pointmaze-umaze"
    data = maze_dataset(env_name, trajectories=40, steps=300, seed=0)
    cfg = tdsg.config_for(
        "tiny",
        env_name,
        hidden=(128, 128),
        batch_size=256,
        psi_steps=6000,
        vae_steps=1500,
        rl_steps=6000,
        anchor_delta=6.0,
        subgoal_distance=10.0,
    )
    run = trainer.train(
        tmp_path / "run",
        tdsg,
        cfg,
        data,
        env_name,
        "tiny",
        options=trainer.TrainOptions(progress=False, tensorboard=False, log_every=500),
    )
    pol = agents.load_policy(run)
    env = envs.make(env_name)
    tasks = [((1, 1), (1, 2)), ((1, 3), (2, 3)), ((3, 2), (3, 1)), ((1, 2), (1, 3))]
    ok = sum(_rollout(pol, env, s, g, 150, seed=k) for k, (s, g) in enumerate(tasks * 2))

    class Still:
        def __call__(self, obs, goal):
            return np.zeros(2)

    base = sum(_rollout(Still(), env, s, g, 150, seed=k) for k, (s, g) in enumerate(tasks * 2))
    assert ok >= 6 and ok > base, (ok, base)
