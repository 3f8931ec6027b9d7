"""GCBC on camera frames through the product (issue 32 item 4): `tdsg collect --camera` -> `tdsg bag
convert` with config/bag_map_camera.yaml -> `tdsg train --env visual-pointmaze-medium --set
encoder=small` -> `tdsg eval` on the visual env, whose rollouts feed the policy the env's frames and
the goal frame rendered at the goal. Also: the trainer's image path learns an action it can only read
from the frames, batches come from the memory map with replayable crops, and bad input is one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from visual_fixtures import camera_dataset, squares

from tdsg_learning import agents, envs
from tdsg_learning.agents import gcbc
from tdsg_learning.data import dataset as ds
from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.evaluation import rollouts
from tdsg_learning.evaluation.evaluate import evaluate
from tdsg_learning.training import env_check, trainer
from tdsg_ros.bag.convert import convert

REPO = Path(__file__).resolve().parents[2]
CAMERA_MAP = REPO / "config" / "bag_map_camera.yaml"
ENV = "visual-pointmaze-medium"


def _tdsg(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-P", "-m", "tdsg_ros.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)


@pytest.fixture(scope="module")
def camera_data(tmp_path_factory) -> Path:
    """A converted `collect --camera` bag: 600 pointmaze-medium steps with their 64x64 frames."""
    return camera_dataset(tmp_path_factory.mktemp("visual"), seed=5, steps=600)


@pytest.fixture(scope="module")
def visual_run(camera_data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "vgcbc"
    res = _tdsg("train", "--dataset", str(camera_data), "--env", ENV, "--method", "gcbc", "--preset", "tiny",
                "--set", "encoder=small", "--set", "steps=60", "--set", "encoder_dim=32", "--steps-budget",
                "--threads", "1", "--no-progress", "--out", str(out))  # fmt: skip
    assert res.returncode == 0, res.stderr
    return out


def test_cli_trains_gcbc_on_the_frames_of_a_camera_bag(visual_run):
    record = json.loads((visual_run / "config.json").read_text())
    assert record["env"] == ENV and record["method"] == "gcbc"
    assert record["config"]["encoder"] == "small" and record["config"]["image_shape"] == [64, 64, 3]
    assert record["config"]["proprio"] is False  # the point: the frame is its whole observation
    pol = agents.load_policy(visual_run)
    assert pol.image_shape == (64, 64, 3) and pol.cond_dim == 64 * 64 * 3
    env = envs.make(ENV, seed=0)
    obs = env.reset(start_cell=(1, 1), goal_cell=(6, 6), seed=0)
    goal, frame, goal_frame = env.goal_observation(), env.image(), env.goal_image()
    a = pol(obs, goal, image=frame, goal_image=goal_frame)
    assert a.shape == (2,) and np.all(np.abs(a) <= 1)
    # The policy reads the frames, not the state vector: another goal frame, another action; another
    # state vector with the same frames, the same action.
    other = env.image()[::-1].copy()
    assert not np.allclose(pol(obs, goal, image=frame, goal_image=other), a)
    np.testing.assert_array_equal(pol(obs + 5.0, goal, image=frame, goal_image=goal_frame), a)
    # The split calls agree with the combined one (a flat method's cond: the goal frame).
    cond = pol.subgoal(obs, goal, goal_image=goal_frame)
    np.testing.assert_array_equal(pol.act(obs, cond, image=frame), a)
    env.close()


def test_eval_rolls_out_on_the_visual_env_with_its_frames(visual_run, tmp_path):
    rep = evaluate(visual_run, ENV, episodes=1, workers=1, max_steps=15, render=False, figure=False,
                   show_progress=False, out=tmp_path / "eval.json")  # fmt: skip
    assert rep["episodes"] == 5 and len(rep["episodes_detail"]) == 5
    # Episode 1 replayed by hand with the env's frame and the goal frame: the same final distance.
    spec = rollouts.episode_specs(ENV, "suite", 1)[1]
    pol = agents.load_policy(visual_run)
    env = envs.make(ENV)
    env.reset(start_cell=spec.start_cell, goal_cell=spec.goal_cell, seed=spec.seed)
    goal, goal_frame = env.goal_observation(), env.goal_image()

    def replay(goal_frame: np.ndarray | None) -> float:
        obs = env.reset(start_cell=spec.start_cell, goal_cell=spec.goal_cell, seed=spec.seed)
        for _ in range(15):
            frame = env.image()
            target = frame if goal_frame is None else goal_frame
            obs = env.step(pol(obs, goal, image=frame, goal_image=target)).obs
        return float(np.linalg.norm(rollouts.body_xy(env) - np.asarray(env.goal_xy)[:2]))

    got = rep["episodes_detail"][1]["final_distance"]
    # Batched vs single forwards differ by float noise (~1e-7 m here); with the state's own frame as the
    # goal the barely trained policy ends ~3e-4 m elsewhere.
    assert got == pytest.approx(replay(goal_frame), abs=2e-6)
    assert abs(got - replay(None)) > 2e-5
    env.close()


def test_cli_eval_of_a_camera_run_on_a_state_env_is_one_line(visual_run):
    res = _tdsg("eval", str(visual_run), "--env", "pointmaze-medium", "--episodes", "1", "--workers", "1",
                "--max-steps", "5", "--no-render", "--no-figure")  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert "reads camera frames" in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_wrong_frames_are_refused_naming_the_input(visual_run):
    pol = agents.load_policy(visual_run)
    obs, frame = np.zeros(4), np.zeros((64, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="image: expected uint8"):
        pol(obs, obs, image=np.zeros((32, 32, 3), np.uint8), goal_image=frame)
    with pytest.raises(ValueError, match="goal_image: expected uint8"):
        pol(obs, obs, image=frame, goal_image=frame.astype(np.float32))
    with pytest.raises(ValueError, match="goal_image: this gcbc run reads uint8 camera frames"):
        pol.subgoal(obs, obs)


def test_trainer_learns_an_action_only_the_frames_show(tmp_path, one_torch_thread):
    """Actions = where the square is in the state frame; the state vectors are noise. Trained through
    trainer.train and loaded as a Policy, GCBC with an encoder predicts them from the frames."""
    rng = np.random.default_rng(0)
    frames, actions = squares(rng, 512)
    obs = rng.normal(size=(512, 4)).astype(np.float32)
    term = np.zeros(512, np.float32)
    term[63::64] = 1
    meta = {"env": "pointmaze-medium", "observation_fields": ["x", "y", "vx", "vy"]}
    data = ds.Dataset(obs, actions, term, meta, frames)
    cfg = gcbc.config_for("tiny", ENV, encoder="small", encoder_dim=64, hidden=[64], steps=300, lr=1e-3,
                          crop_pad=1)  # fmt: skip
    run = trainer.train(tmp_path / "run", gcbc, cfg, data, ENV, "tiny",
                        options=trainer.TrainOptions(progress=False, tensorboard=False))  # fmt: skip
    pol = agents.load_policy(run)
    pred = pol(obs, obs, image=frames, goal_image=frames)
    baseline = float(np.square(actions - actions.mean(0)).mean())  # the best frame-blind answer
    mse = float(np.square(pred - actions).mean())
    assert mse < 0.3 * baseline, (mse, baseline)


def test_batches_come_from_the_memory_map_with_replayable_crops(camera_data):
    data = ds.load(camera_data)
    assert isinstance(data.images, np.memmap)
    gc = GCDataset(data.observations, data.actions, data.terminals, seed=3, images=data.images)
    assert gc.images is data.images and gc.image_shape == (64, 64, 3)  # no copy made
    idx = gc.sample_indices(16)
    np.testing.assert_array_equal(gc.frames(idx).numpy(), data.images[idx.numpy()])
    state = gc.rng_state()
    first = gc.crop_offsets(16, 4)
    assert int(first.min()) >= 0 and int(first.max()) <= 8
    gc.set_rng_state(state)
    assert torch.equal(gc.crop_offsets(16, 4), first)


def test_bad_camera_input_is_one_line_exit_2(camera_data, tmp_path):
    plain = convert(Path(camera_data).parent / "bag", tmp_path / "plain.npz").out  # the states only
    cases = [
        (plain, ["--set", "encoder=small"], "has no images"),
        (camera_data, ["--set", "encoder=resnet"], "encoder 'resnet'"),
        (camera_data, ["--set", "proprio=true"], "proprio: only with an image encoder"),
    ]
    for dataset, extra, needle in cases:
        res = _tdsg("train", "--dataset", str(dataset), "--env", ENV, "--method", "gcbc", "--preset", "tiny",
                    "--out", str(tmp_path / "never"), "--no-progress", *extra)  # fmt: skip
        assert res.returncode == 2, (extra, res.stderr)
        assert needle in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert not (tmp_path / "never" / "config.json").exists()


def test_frames_of_another_size_or_view_do_not_fit_the_visual_env():
    n = 4
    obs, act, term = np.zeros((n, 4), np.float32), np.zeros((n, 2), np.float32), np.ones(n, np.float32)
    meta = {"env": "pointmaze-medium", "observation_fields": ["x", "y", "vx", "vy"]}
    small = ds.Dataset(obs, act, term, meta, np.zeros((n, 32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match=r"images are \[32, 32, 3\].*resize: \[64, 64\]"):
        env_check.check_dataset(small, ENV, "d.npz")
    overview = ds.Dataset(obs, act, term, {**meta, "collector": {"camera_view": "overview"}},
                          np.zeros((n, 64, 64, 3), np.uint8))  # fmt: skip
    with pytest.raises(ValueError, match="camera_view 'overview'"):
        env_check.check_dataset(overview, ENV, "d.npz")
    env_check.check_dataset(ds.Dataset(obs, act, term, meta, np.zeros((n, 64, 64, 3), np.uint8)), ENV, "d")
    with pytest.raises(ValueError, match="recorded on 'pointmaze-large'"):
        env_check.check_dataset(ds.Dataset(obs, act, term, {**meta, "env": "pointmaze-large"}), ENV, "d")


@pytest.mark.parametrize("method", ["gcbc", "hiql"])
def test_a_resumed_camera_run_equals_a_straight_one(method, tmp_path, one_torch_thread):
    """A camera run stopped after a checkpoint and resumed (its config with the image_shape the trainer
    set must match the stored one) replays the straight run's frames and crops, bit for bit."""
    from safetensors.torch import load_file

    from tdsg_learning.training import rundir

    rng = np.random.default_rng(3)
    frames, actions = squares(rng, 256)
    obs = rng.normal(size=(256, 4)).astype(np.float32)
    term = np.zeros(256, np.float32)
    term[63::64] = 1
    data = ds.Dataset(obs, actions, term, {"observation_fields": ["x", "y", "vx", "vy"]}, frames)
    agent = agents.agent_module(method)
    cfg = agent.config_for("tiny", ENV, encoder="small", encoder_dim=16, hidden=[16], steps=24, batch_size=16)
    opts = {"progress": False, "tensorboard": False, "checkpoint_every": 1000}
    full, part = trainer.TrainOptions(**opts), trainer.TrainOptions(**opts, stop_after=11)
    straight = trainer.train(tmp_path / "a", agent, cfg, data, ENV, "tiny", options=full)
    trainer.train(tmp_path / "b", agent, cfg, data, ENV, "tiny", options=part)
    resumed = trainer.train(tmp_path / "b", agent, cfg, data, ENV, "tiny", resume=True, options=full)
    a, b = load_file(str(straight / rundir.WEIGHTS)), load_file(str(resumed / rundir.WEIGHTS))
    assert a.keys() == b.keys() and any("encoder" in k for k in a)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_diagnose_refuses_a_camera_run_in_one_line(visual_run):
    res = _tdsg("diagnose", str(visual_run), "--episodes", "1")
    assert res.returncode == 2 and "a camera run (gcbc on frames)" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
