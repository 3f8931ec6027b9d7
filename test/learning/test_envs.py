"""Maze environments and the waypoint oracle, with real MuJoCo rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from tdsg_learning import envs
from tdsg_learning.envs import tasks
from tdsg_learning.envs.oracle import WaypointOracle


@pytest.mark.parametrize("name", ["pointmaze-medium", "pointmaze-large"])
def test_oracle_without_noise_solves_every_task(name: str) -> None:
    env = envs.make(name, seed=0)
    oracle = WaypointOracle(env, noise=0.0)
    for task in tasks.suite(name):
        obs = env.reset(task.start_cell, task.goal_cell)
        assert env.maze.xy_to_cell(*obs[:2]) == task.start_cell
        solved = False
        for _ in range(tasks.max_steps(name)):
            res = env.step(oracle.action(obs))
            obs = res.obs
            # The success flag is gymnasium-robotics' own; check it against the distance.
            dist = np.linalg.norm(obs[:2] - env.goal_xy)
            assert res.success == (dist <= tasks.SUCCESS_RADIUS)
            if res.success:
                solved = True
                break
        assert solved, f"{name} task {task.task_id} not solved"


def test_point_observation_goal_and_body_state() -> None:
    env = envs.make("pointmaze-medium", seed=1)
    assert (env.obs_dim, env.act_dim, env.dt) == (4, 2, 0.01)
    assert env.observation_fields == ["x", "y", "vx", "vy"]
    env.reset((1, 1), (6, 6))
    gx, gy = env.goal_xy
    np.testing.assert_array_equal(env.goal_observation(), [gx, gy, 0.0, 0.0])
    # gymnasium-robotics puts the goal within +-0.25 of the cell centre.
    assert np.abs(env.goal_xy - env.maze.cell_to_xy(6, 6)).max() <= 0.25
    t0 = env.sim_time
    res = env.step(np.array([5.0, -5.0]))  # clipped to [1, -1]
    assert env.sim_time == pytest.approx(t0 + 0.01)
    # Euler step of a unit-gear force on the point: velocity grows in the commanded direction.
    assert res.obs[2] > 0 > res.obs[3]
    pos, quat = env.body_pose()
    np.testing.assert_array_equal(pos[:2], res.obs[:2])
    np.testing.assert_array_equal(quat, [0, 0, 0, 1])
    lin, ang = env.body_twist()
    np.testing.assert_array_equal(lin[:2], res.obs[2:4])
    assert env.joint_state()[0] == []
    env.set_goal_xy(np.array([0.5, 0.5]))
    np.testing.assert_array_equal(env.goal_xy, [0.5, 0.5])
    # sim_time keeps running over resets (it drives /clock).
    env.reset()
    assert env.sim_time == pytest.approx(t0 + 0.01)
    with pytest.raises(ValueError, match="start_cell"):
        env.reset(start_cell=(0, 0))


def test_same_seed_same_rollout() -> None:
    def roll(seed: int) -> np.ndarray:
        env = envs.make("pointmaze-large", seed=seed)
        oracle = WaypointOracle(env, noise=0.5, rng=np.random.default_rng(seed))
        obs = env.reset()
        out = [obs]
        for _ in range(50):
            obs = env.step(oracle.action(obs)).obs
            out.append(obs)
        return np.array(out)

    np.testing.assert_array_equal(roll(4), roll(4))
    assert not np.array_equal(roll(4), roll(5))


def test_giant_env_has_ogbench_walls() -> None:
    import mujoco

    from tdsg_learning.envs.maze import GIANT

    env = envs.make("pointmaze-giant")
    model = env._mj.model
    names = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(model.ngeom)}
    walls = {f"block_{i}_{j}" for i, row in enumerate(GIANT) for j, v in enumerate(row) if v == 1}
    assert walls <= names
    assert not any(n and n.startswith("block_") and n not in walls for n in names)
    assert env.max_episode_steps == 2000


def test_antmaze_observation_is_qpos_qvel() -> None:
    env = envs.make("antmaze-medium", seed=0)
    assert (env.obs_dim, env.act_dim) == (29, 8)
    obs = env.reset((1, 1), (6, 6))
    for _ in range(5):
        obs = env.step(np.full(8, 0.5)).obs
    data = env._mj.data
    np.testing.assert_array_equal(obs, np.concatenate([data.qpos, data.qvel]))
    assert len(env.observation_fields) == 29
    names, pos, vel = env.joint_state()
    assert len(names) == 8
    np.testing.assert_array_equal(pos, obs[7:15])
    np.testing.assert_array_equal(vel, obs[21:29])
    goal = env.goal_observation()
    np.testing.assert_array_equal(goal[:2], env.goal_xy)
    assert goal[2] == 0.75 and goal[3] == 1.0 and not goal[15:].any()
    # Twist in the body frame has the world-frame speed.
    lin, _ = env.body_twist()
    assert np.linalg.norm(lin) == pytest.approx(np.linalg.norm(obs[15:18]))
    with pytest.raises(ValueError, match="point mass"):
        WaypointOracle(env)


@pytest.mark.parametrize("name", ["pointmaze-medium", "antmaze-medium"])
def test_making_an_env_leaves_no_model_file_behind(name: str, tmp_path, monkeypatch) -> None:
    """gymnasium-robotics writes each maze model to a new temp file; the env deletes it once loaded."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where its TemporaryDirectory lands
    env = envs.make(name, seed=0)
    assert list(tmp_path.iterdir()) == []
    env.reset()
    assert np.isfinite(env.step(np.zeros(env.act_dim)).obs).all()  # the loaded model still runs


def test_unknown_env_name() -> None:
    with pytest.raises(ValueError, match="pointmaze-medium"):
        envs.make("pointmaze-huge")


def test_oracle_action_is_the_pd_law_with_noise() -> None:
    """The oracle's scalar fast path against the vector formula of DESIGN §4, step by step."""
    from tdsg_learning.envs.oracle import KD, KP

    env = envs.make("pointmaze-large", seed=0)
    oracle = WaypointOracle(env, noise=0.5, rng=np.random.default_rng(1))
    ref_rng = np.random.default_rng(1)
    obs = env.reset()
    free = env.maze.free_cells()
    for i in range(2000):
        a = oracle.action(obs)
        w = oracle.waypoint(obs[:2])
        ref = np.clip(KP * (w - obs[:2]) - KD * obs[2:4] + ref_rng.normal(0.0, 0.5, size=2), -1.0, 1.0)
        np.testing.assert_array_equal(a, ref)
        # The waypoint is the centre of a neighbouring cell one BFS step closer (or the goal).
        cell = env.maze.xy_to_cell(*obs[:2])
        goal_cell = env.maze.xy_to_cell(*env.goal_xy)
        if cell != goal_cell:
            dist = env.maze.bfs_distances(goal_cell)
            nxt = env.maze.xy_to_cell(*w)
            assert nxt in env.maze.neighbours(cell) and dist[nxt] == dist[cell] - 1
        obs = env.step(a).obs
        if i % 300 == 0:
            env.set_goal_xy(np.array(env.maze.cell_to_xy(*free[i % len(free)])))


def test_fast_point_step_matches_gymnasium_robotics_bit_for_bit() -> None:
    fast = envs.make("pointmaze-medium", seed=5)
    ref = envs.make("pointmaze-medium", seed=5)
    ref._fast_point = False  # gymnasium-robotics' own PointMazeEnv.step
    rng = np.random.default_rng(0)
    o1, o2 = fast.reset((1, 1), (2, 2)), ref.reset((1, 1), (2, 2))
    np.testing.assert_array_equal(o1, o2)
    successes = 0
    for k in range(3000):
        a = rng.uniform(-1.5, 1.5, size=2)  # also out of range: both clip
        r1, r2 = fast.step(a), ref.step(a)
        np.testing.assert_array_equal(r1.obs, r2.obs)
        np.testing.assert_array_equal(fast._mj.data.qacc, ref._mj.data.qacc)
        assert r1.success == r2.success
        successes += r1.success
        if k % 500 == 499:  # new goals near the body so that success flips on and off
            g = r1.obs[:2] + rng.uniform(-0.6, 0.6, size=2)
            fast.set_goal_xy(g)
            ref.set_goal_xy(g)
    assert successes > 0
