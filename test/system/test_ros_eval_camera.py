"""A camera run's `tdsg ros eval --record` bag holds the camera topics, and `tdsg bag convert --camera`
turns it back into a dataset whose every observation has the frame the sim bridge rendered for that
state (issue 32 item 5). Real DDS, a real bag, real MuJoCo frames."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_harness import error_line, run_cli
from visual_fixtures import ENV, camera_dataset

pytestmark = pytest.mark.ros
MAX_STEPS = 12


@pytest.fixture(scope="module")
def camera_run(tmp_path_factory):
    """A tiny GCBC camera run (30 steps on a 300-step `collect --camera` bag)."""
    import torch

    from tdsg_learning import agents
    from tdsg_learning.data import dataset as ds
    from tdsg_learning.training import trainer

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("camera-run")
    data = ds.load(camera_dataset(root, seed=5, steps=300, episode_steps=150))
    agent = agents.agent_module("gcbc")
    cfg = agent.config_for("tiny", ENV, encoder="small", encoder_dim=32, steps=30)
    return trainer.train(root / "run", agent, cfg, data, ENV, "tiny",
                         options=trainer.TrainOptions(progress=False, tensorboard=False))  # fmt: skip


def _max_pixel_error(frames: np.ndarray, observations: np.ndarray) -> np.ndarray:
    """Per row: the largest difference between the recorded frame and the camera's frame of that
    row's state rendered here (llvmpipe rounds an odd pixel by one level between contexts)."""
    from tdsg_learning import envs

    env = envs.make(ENV)
    try:
        return np.array([
            int(np.abs(env.camera.render_qpos(obs[:2].astype(np.float64)).astype(int) - frame).max())
            for frame, obs in zip(frames, observations, strict=True)
        ])  # fmt: skip
    finally:
        env.close()


def test_ros_eval_bag_of_a_camera_run_converts_back_into_its_frames(camera_run, tmp_path):
    from tdsg_learning.data.dataset import load

    bag, out = tmp_path / "bag", tmp_path / "eval-ros.json"
    proc = run_cli("ros", "eval", "--run", str(camera_run), "--episodes", "1", "--max-steps", str(MAX_STEPS),
                   "--record", str(bag), "--out", str(out), timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    meta = (bag / "metadata.yaml").read_text()
    assert "/camera/image_raw" in meta and "/camera/camera_info" in meta, meta
    episodes = json.loads(out.read_text())["episodes"]

    converted = run_cli("bag", "convert", str(bag), "--camera", "--staleness", "5", "--no-progress",
                        "--out", str(tmp_path / "ds.npz"))  # fmt: skip
    assert converted.returncode == 0, converted.stderr
    ds = load(tmp_path / "ds.npz")
    assert ds.images is not None and ds.images.shape == (len(ds), 64, 64, 3) and ds.images.dtype == np.uint8
    assert ds.metadata["image"]["topic"] == "/camera/image_raw"
    assert int(ds.terminals.sum()) == len(episodes) == 5
    steps = sum(e["steps"] for e in episodes)
    assert steps <= len(ds) <= steps + len(episodes)
    # Each row's frame is its own state's: a frame held over from the previous state would be off
    # by far more than one level (the point moves a few pixels a step at the start of an episode).
    errors = _max_pixel_error(ds.images, ds.observations)
    assert errors.max() <= 2, np.flatnonzero(errors > 2)
    moved = np.flatnonzero(np.abs(np.diff(ds.observations[:, :2], axis=0)).max(axis=1) > 0.05) + 1
    assert moved.size, "the point never moved"
    shifted = _max_pixel_error(ds.images[moved - 1], ds.observations[moved])
    assert shifted.min() > 2, shifted


def test_a_camera_run_on_a_state_env_is_refused_before_any_node_starts(camera_run, tmp_path):
    """Without the camera the bridge sends no frame: every command would wait out its frame timeout
    and be a zero one (it ran at 1 step/s). One line, exit 2, no bag."""
    bag = tmp_path / "bag"
    proc = run_cli("ros", "eval", "--run", str(camera_run), "--env", "pointmaze-medium", "--episodes", "1",
                   "--max-steps", "3", "--record", str(bag), "--out", str(tmp_path / "e.json"))  # fmt: skip
    error_line(proc, 2, r"reads camera frames .*run it on a camera env .*not 'pointmaze-medium'")
    assert not bag.exists()


def test_convert_camera_refuses_a_map_and_a_bag_without_frames(tmp_path):
    from tdsg_ros.bag.collect import CollectConfig, collect

    collect(CollectConfig(env="pointmaze-medium", steps=20, episode_steps=10, seed=1), tmp_path / "bag")
    error_line(run_cli("bag", "convert", str(tmp_path / "bag"), "--camera", "--out", str(tmp_path / "x.npz")),
               2, r"topic /camera/image_raw is not in the bag")  # fmt: skip
    map_file = tmp_path / "map.yaml"
    map_file.write_text("observation: [{topic: /tdsg/observation}]\naction: {topic: /tdsg/command}\n")
    proc = run_cli("bag", "convert", str(tmp_path / "bag"), "--camera", "--map", str(map_file),
                   "--out", str(tmp_path / "y.npz"))  # fmt: skip
    error_line(proc, 2, "--camera applies to the default topic map")
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "y.npz").exists()
