"""The evaluator: success as the env signals it, intervals, worker independence, output files."""

from __future__ import annotations

import functools
import json
import math

import imageio.v2 as imageio
import numpy as np
import pytest

from tdsg_learning import envs
from tdsg_learning.envs import tasks
from tdsg_learning.evaluation import evaluate, oracle_policy, recording, rollouts, stats
from tdsg_learning.viz import figure4, media

ENV = "pointmaze-medium"


class StillPolicy:
    """Zero action: the point stays near its start (never reaches a far goal)."""

    method = "still"
    anchor_observations = None

    def subgoal(self, obs, goal):
        return np.asarray(goal)

    def act(self, obs, cond):
        return np.zeros(np.asarray(obs).shape[:-1] + (2,))

    def __call__(self, obs, goal):
        return self.act(obs, self.subgoal(obs, goal))

    def subgoal_observation(self, obs, goal):
        return None


def _reference_rollout(policy, spec: rollouts.EpisodeSpec, limit: int) -> tuple[bool, int, list[bool]]:
    """Independent loop: success = body within SUCCESS_RADIUS of the goal, computed here from positions."""
    env = envs.make(ENV)
    obs = env.reset(start_cell=spec.start_cell, goal_cell=spec.goal_cell, seed=spec.seed)
    goal = env.goal_observation()
    env_flags = []
    for t in range(limit):
        res = env.step(policy(obs, goal))
        obs = res.obs
        env_flags.append(res.success)
        if np.linalg.norm(env.body_pose()[0][:2] - env.goal_xy) <= tasks.SUCCESS_RADIUS:
            return True, t + 1, env_flags
    return False, limit, env_flags


def test_wilson_interval_matches_reference_values():
    # Reference values of the 95% Wilson score interval (z = 1.96), computed by hand.
    lo, hi = stats.wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = stats.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = stats.wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.7225, abs=1e-4)
    # Symmetric in successes/failures, and narrower with more episodes.
    assert stats.wilson_interval(3, 20)[0] == pytest.approx(1 - stats.wilson_interval(17, 20)[1])
    assert np.diff(stats.wilson_interval(50, 100)) < np.diff(stats.wilson_interval(5, 10))


def test_success_equals_env_signal_and_distance_rule():
    """Per episode, the evaluator's success and step count equal an independent distance-based rollout."""
    policy = oracle_policy.OraclePolicy(ENV)
    specs = rollouts.episode_specs(ENV, "suite", 1)
    limit = tasks.max_steps(ENV)
    results = rollouts.run_episodes(policy, ENV, specs, batch=3)
    assert [r.task_id for r in results] == [1, 2, 3, 4, 5]
    for spec, r in zip(specs, results, strict=True):
        ok, steps, env_flags = _reference_rollout(policy, spec, limit)
        assert r.success == ok and r.steps == steps
        # The env's own signal fires exactly at the step the distance rule does, not before.
        assert env_flags[-1] is True and not any(env_flags[:-1])
        assert r.final_distance <= tasks.SUCCESS_RADIUS
    assert all(r.success for r in results)  # the noise-free oracle solves every medium task

    still = rollouts.run_episodes(StillPolicy(), ENV, specs, max_steps=40)
    for spec, r in zip(specs, still, strict=True):
        ok, steps, _ = _reference_rollout(StillPolicy(), spec, 40)
        assert (r.success, r.steps) == (ok, steps) == (False, 40)
        assert r.final_distance > tasks.SUCCESS_RADIUS


def test_summary_counts_and_intervals():
    rs = [
        rollouts.EpisodeResult(
            i, 1 + i // 4, (1, 1), (6, 6), success=(i % 4) < (i // 4), steps=10, final_distance=0
        )
        for i in range(12)
    ]  # task 1: 0/4, task 2: 1/4, task 3: 2/4
    s = stats.summarize(rs)
    assert [s["per_task"][k]["successes"] for k in ("1", "2", "3")] == [0, 1, 2]
    assert s["successes"] == 3 and s["success"] == pytest.approx(0.25)
    assert s["ci95"] == pytest.approx(list(stats.wilson_interval(3, 12)))
    assert s["task_mean_success"] == pytest.approx(np.mean([0, 0.25, 0.5]))


def test_random_pairs_are_far_apart_and_seeded():
    a = rollouts.episode_specs("pointmaze-large", "random", 30, seed=3)
    b = rollouts.episode_specs("pointmaze-large", "random", 30, seed=3)
    c = rollouts.episode_specs("pointmaze-large", "random", 30, seed=4)
    assert a == b and a != c and len(a) == 30
    maze = envs.make("pointmaze-large").maze
    assert all(maze.bfs_distances(s.goal_cell)[s.start_cell] >= 6 for s in a)
    with pytest.raises(ValueError, match="task set"):
        rollouts.episode_specs(ENV, "bogus", 3)


def _grid_bfs(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> int:
    """Cell steps between two free cells, by a plain BFS on the free mask (independent of MazeGeometry)."""
    from collections import deque

    seen, queue = {start: 0}, deque([start])
    while queue:
        r, c = queue.popleft()
        if (r, c) == goal:
            return seen[(r, c)]
        for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if free[nr, nc] and (nr, nc) not in seen:
                seen[(nr, nc)] = seen[(r, c)] + 1
                queue.append((nr, nc))
    raise AssertionError("unreachable")


def test_far_set_and_min_bfs():
    from tdsg_learning.envs import maze

    free = maze.geometry("giant").free_mask
    far = rollouts.episode_specs("pointmaze-giant", "far", 40, seed=1)
    assert len(far) == 40 and all(_grid_bfs(free, s.start_cell, s.goal_cell) >= 15 for s in far)
    custom = rollouts.episode_specs("pointmaze-giant", "random", 40, seed=1, min_bfs=25)
    assert all(_grid_bfs(free, s.start_cell, s.goal_cell) >= 25 for s in custom)
    assert tasks.max_bfs("pointmaze-medium") == 11
    with pytest.raises(ValueError, match="15 or more"):
        rollouts.episode_specs("pointmaze-medium", "far", 5)  # medium has no pair that far apart


def test_evaluate_writes_json_videos_and_figure_independent_of_workers(tmp_path):
    factory = functools.partial(oracle_policy.OraclePolicy, ENV)
    one = evaluate.evaluate(
        tmp_path / "w1",
        ENV,
        episodes=2,
        workers=1,
        policy_factory=factory,
        render=False,
        figure=False,
        show_progress=False,
    )
    two = evaluate.evaluate(
        tmp_path / "w2",
        ENV,
        episodes=2,
        workers=2,
        policy_factory=factory,
        render=True,
        figure=True,
        show_progress=False,
    )
    # Same seeds per episode index: the split over worker processes changes nothing.
    assert one["episodes_detail"] == two["episodes_detail"]
    data = json.loads((tmp_path / "w2" / "eval.json").read_text())
    assert (
        data["episodes"] == 10
        and data["success"] == 1.0
        and set(data["per_task"]) == {"1", "2", "3", "4", "5"}
    )
    assert data["ci95"][1] == 1.0 and 0.6 < data["ci95"][0] < 0.8
    for tid in "12345":
        frames = imageio.mimread(tmp_path / "w2" / "videos" / f"{ENV}-task{tid}.gif")
        # One frame every 5 steps of a 100-200 step episode, and the body visibly moves.
        assert len(frames) > 10 and frames[0].shape[2] in (3, 4)
        assert not np.array_equal(frames[0], frames[-1])
    fig = imageio.imread(tmp_path / "w2" / "figures" / f"{ENV}-figure4.png")
    assert fig.shape[0] > 300 and fig.shape[1] > 300
    # No temp files left behind by the atomic writes.
    assert not list((tmp_path / "w2").rglob(".*tmp*"))


def test_figure4_rollout_draws_dataset_anchors_and_subgoals(tmp_path):
    policy = oracle_policy.OraclePolicy(ENV)
    spec = rollouts.episode_specs(ENV, "suite", 1)[0]
    ro = recording.record_rollout(policy, ENV, spec)
    assert ro.success and len(ro.subgoal_xy) == len(ro.xy) - 1
    # Subgoals of the oracle are the cell centres along the BFS path.
    maze = envs.make(ENV).maze
    centres = {maze.cell_to_xy(*c) for c in maze.shortest_path(spec.start_cell, spec.goal_cell)}
    assert all(tuple(p) in centres or np.linalg.norm(p - ro.goal_xy) < 1e-9 for p in ro.subgoal_xy)
    rng = np.random.default_rng(0)
    free = np.array([maze.cell_to_xy(*c) for c in maze.free_cells()])
    figure4.figure4(tmp_path / "f.png", ENV, ro, free + rng.uniform(-0.4, 0.4, free.shape), free[::3])
    img = imageio.imread(tmp_path / "f.png")
    assert img.ndim == 3 and math.prod(img.shape[:2]) > 300 * 300


def test_tdsg_eval_cli_oracle_and_bad_run_dir(tmp_path):
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "tdsg_ros.cli", "eval"]
    args = [str(tmp_path / "o"), "--env", ENV, "--oracle", "--episodes", "1", "--workers", "1", "--no-render"]
    ok = subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr[-2000:]
    data = json.loads((tmp_path / "o" / "eval.json").read_text())
    assert data["success"] == 1.0 and data["episodes"] == 5 and "success 100.0%" in ok.stdout
    assert (tmp_path / "o" / "figures" / f"{ENV}-figure4.png").exists()
    bad = subprocess.run([*cmd, str(tmp_path / "nothing")], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "config.json not found" in bad.stderr


def test_ant_frames_show_the_whole_maze_from_above_with_the_ant_where_it_is():
    # gymnasium's own Ant camera sees only floor in a maze; the overview camera must put the ant
    # on screen at its world position (north up), for any start cell.
    env = envs.make("antmaze-medium", render_mode="rgb_array")
    recording._set_up_renderer(env, media.ANT_FRAME_SIZE)
    maze = env.maze
    rows, cols = np.asarray(maze.maze_map).shape
    distance = recording.OVERVIEW_DISTANCE * max(rows, cols) * maze.scale
    fovy = float(env._mj.model.vis.global_.fovy)
    px_per_m = media.ANT_FRAME_SIZE / (2 * distance * math.tan(math.radians(fovy) / 2))
    frames, where = [], []
    for cell in [(1, 1), (6, 6)]:
        env.reset(start_cell=cell, goal_cell=(3, 3), seed=0)
        frames.append(np.asarray(env.render()).astype(int))
        where.append(rollouts.body_xy(env))
    assert frames[0].shape == (media.ANT_FRAME_SIZE, media.ANT_FRAME_SIZE, 3)
    changed = np.abs(frames[0] - frames[1]).sum(-1) > 60
    ys, xs = np.nonzero(changed)
    half = media.ANT_FRAME_SIZE / 2
    for xy in where:
        px = half + px_per_m * xy[0], half - px_per_m * xy[1]  # the maze is centred on the origin
        near = np.hypot(xs - px[0], ys - px[1]) < 2.0 * px_per_m  # the ant's legs span ~2 m
        assert near.sum() > 20, f"no ant pixels near {xy} (pixel {px})"
    # Only the ant moved between the two frames: walls and floor are the same picture.
    assert changed.mean() < 0.02
    env.close()


def test_falls_are_counted_for_legged_bodies_only():
    from tdsg_learning import envs
    from tdsg_learning.evaluation import rollouts, stats

    assert rollouts.fall_rule("pointmaze-medium") is None
    fallen = rollouts.fall_rule("antmaze-medium")
    env = envs.make("antmaze-medium")
    obs = env.reset(seed=0)
    env.close()
    assert not fallen(obs)
    on_back = obs.copy()
    on_back[3:7] = [0.0, 1.0, 0.0, 0.0]  # rolled 180° about x
    low = obs.copy()
    low[2] = 0.05  # torso on the floor
    high = obs.copy()
    high[2] = 1.5  # a hop: not a fall (the collector's upper bound is dropped here)
    assert fallen(on_back) and fallen(low) and not fallen(high)
    res = [rollouts.EpisodeResult(i, 1, (1, 1), (2, 2), False, 10, 1.0, fell=i < 2) for i in range(5)]
    assert stats.summarize(res)["falls"] == 2
