"""Shared pieces of the camera-run tests (test/learning/test_visual_*.py): a small camera dataset
from a real `tdsg collect --camera` bag, frames whose only content is a square's position, and the
check that `evaluate` on a visual env is the rollout a reader would write by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
ENV = "visual-pointmaze-medium"


def camera_dataset(root: Path, seed: int, steps: int = 400, episode_steps: int = 200) -> Path:
    """`steps` of pointmaze-medium with the 64x64 follow camera, collected and converted (.npz)."""
    from tdsg_ros.bag.collect import CollectConfig, collect
    from tdsg_ros.bag.convert import convert

    cfg = CollectConfig(
        env="pointmaze-medium", steps=steps, episode_steps=episode_steps, seed=seed, camera=True
    )
    collect(cfg, root / "bag")
    camera_map = yaml.safe_load((REPO / "config" / "bag_map_camera.yaml").read_text())
    return convert(root / "bag", root / "cam.npz", topic_map=camera_map).out


def squares(rng: np.random.Generator, n: int, size: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """n frames each holding one white 6x6 square, and the square's centre in [-1, 1] (the action)."""
    pos = rng.integers(0, size - 6, size=(n, 2))
    frames = np.zeros((n, size, size, 3), np.uint8)
    for k, (r, c) in enumerate(pos):
        frames[k, r : r + 6, c : c + 6] = 255
    return frames, ((pos + 3) / size * 2 - 1).astype(np.float32)


def assert_eval_replays_by_hand(run: Path, index: int, tmp_path: Path, steps: int = 10) -> None:
    """`evaluate` of suite episode `index` (one per task, `steps` long) ends where a hand-written
    rollout with the env's own frames and goal frame ends."""
    from tdsg_learning import agents, envs
    from tdsg_learning.evaluation import rollouts
    from tdsg_learning.evaluation.evaluate import evaluate

    rep = evaluate(run, ENV, episodes=1, workers=1, max_steps=steps, render=False, figure=False,
                   show_progress=False, out=tmp_path / "eval.json")  # fmt: skip
    spec = rollouts.episode_specs(ENV, "suite", 1)[index]
    pol, env = agents.load_policy(run), envs.make(ENV)
    obs = env.reset(start_cell=spec.start_cell, goal_cell=spec.goal_cell, seed=spec.seed)
    goal, goal_frame = env.goal_observation(), env.goal_image()
    for _ in range(steps):
        obs = env.step(pol(obs, goal, image=env.image(), goal_image=goal_frame)).obs
    dist = float(np.linalg.norm(rollouts.body_xy(env) - np.asarray(env.goal_xy)[:2]))
    assert rep["episodes_detail"][index]["final_distance"] == pytest.approx(dist, abs=2e-6)
    env.close()
