"""`tdsg eval`'s camera strips (issue 32 item 5, the demo report's frames): beside each rollout GIF a PNG of
the sim camera's frames along the same rollout and the goal's frame. A camera run's strip holds the frames
its policy was given; a state run's, asked for with camera_frames, frames the sim camera renders for it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from visual_fixtures import ENV, camera_dataset

from tdsg_learning import agents, envs
from tdsg_learning.envs.camera import Camera
from tdsg_learning.evaluation import rollouts
from tdsg_learning.evaluation.evaluate import evaluate
from tdsg_learning.training import trainer
from tdsg_learning.viz.media import evenly

STATE_ENV = "pointmaze-medium"
STEPS = 12  # episode limit: 12 steps, so 13 states, of which the strip shows 6


@pytest.fixture(scope="module")
def camera_data(tmp_path_factory):
    import torch

    from tdsg_learning.data import dataset as ds

    torch.set_num_threads(1)
    return ds.load(camera_dataset(tmp_path_factory.mktemp("strip"), seed=2, steps=300, episode_steps=150))


def _train(root: Path, data, env: str, **camera) -> Path:
    agent = agents.agent_module("gcbc")
    cfg = agent.config_for("tiny", env, steps=30, **camera)
    return trainer.train(root, agent, cfg, data, env, "tiny",
                         options=trainer.TrainOptions(progress=False, tensorboard=False))  # fmt: skip


def _tiles(path: Path, count: int, scale: int = 2) -> tuple[list[np.ndarray], np.ndarray]:
    """The strip's frames and its goal frame, cut out of the PNG at the writer's layout."""
    sheet = np.asarray(Image.open(path).convert("RGB"))[::scale, ::scale]
    assert sheet.shape == (64, count * 64 + (count - 1) * 4 + 16 + 64, 3), sheet.shape
    return [sheet[:, k * 68 : k * 68 + 64] for k in range(count)], sheet[:, -64:]


def _first_states(env_name: str, spec, camera_of) -> tuple[np.ndarray, np.ndarray]:
    """The camera frame of an episode's start state and of its goal, rendered by hand."""
    env = envs.make(env_name)
    env.reset(start_cell=spec.start_cell, goal_cell=spec.goal_cell, seed=spec.seed)
    cam = camera_of(env)
    try:
        return cam.render(), cam.render_goal()
    finally:
        if cam is not getattr(env, "camera", None):
            cam.close()
        env.close()


# One random pair per evaluation: each env builds its MuJoCo renderers (seconds each on a loaded VM).
ONE = {"task_set": "random", "episodes": 1, "workers": 1, "max_steps": STEPS, "figure": False,
       "show_progress": False}  # fmt: skip


def test_camera_run_strip_holds_the_frames_its_policy_saw(camera_data, tmp_path):
    run = _train(tmp_path / "run", camera_data, ENV, encoder="small", encoder_dim=32)
    rep = evaluate(run, ENV, out=tmp_path / "eval.json", **ONE)
    spec = rollouts.episode_specs(ENV, "random", 1)[0]
    assert list(rep["camera_frames"]) == list(rep["videos"]) == [str(spec.task_id)]
    strip = rep["camera_frames"][str(spec.task_id)]
    assert Path(strip["path"]).parent == run / "videos"
    ended = rep["episodes_detail"][0]["steps"]
    assert strip["steps"] == [round(k * ended / 5) for k in range(6)], strip["steps"]  # 13 states: 6 of them
    tiles, goal = _tiles(Path(strip["path"]), 6)
    start, goal_frame = _first_states(ENV, spec, lambda e: e.camera)
    np.testing.assert_array_equal(tiles[0], start)
    np.testing.assert_array_equal(goal, goal_frame)
    assert any(not np.array_equal(t, tiles[0]) for t in tiles[1:]), "the strip shows one frame"


def test_state_run_gets_a_strip_only_when_asked(camera_data, tmp_path):
    run = _train(tmp_path / "run", camera_data, STATE_ENV)
    plain = evaluate(run, STATE_ENV, out=tmp_path / "plain.json", **ONE)
    assert "camera_frames" not in plain and plain["videos"]
    assert not list((run / "videos").glob("*-camera.png"))
    rep = evaluate(run, STATE_ENV, out=tmp_path / "eval.json", camera_frames=4, **ONE)
    spec = rollouts.episode_specs(STATE_ENV, "random", 1)[0]
    strip = rep["camera_frames"][str(spec.task_id)]
    tiles, goal = _tiles(Path(strip["path"]), 4)
    start, goal_frame = _first_states(STATE_ENV, spec, Camera)
    np.testing.assert_array_equal(tiles[0], start)
    np.testing.assert_array_equal(goal, goal_frame)
    with pytest.raises(ValueError, match="camera_frames -1"):
        evaluate(run, STATE_ENV, out=tmp_path / "bad.json", camera_frames=-1, **ONE)


def test_evenly_keeps_the_first_and_last():
    assert evenly(13, 6) == [0, 2, 5, 7, 10, 12]
    assert evenly(3, 6) == [0, 1, 2] and evenly(5, 1) == [4] and evenly(5, 0) == []
