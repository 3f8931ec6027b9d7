"""`tdsg train` end to end (tiny preset): the run directory, exact resume (also after SIGKILL), errors."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from tdsg_fixtures import maze_dataset

from tdsg_learning import agents
from tdsg_learning.agents import tdsg
from tdsg_learning.data import dataset as dataset_lib
from tdsg_learning.training import trainer
from tdsg_learning.util import hardware
from tdsg_ros.cli import main as cli_main

torch.set_num_threads(1)
ENV = "pointmaze-umaze"
STAGES = ["psi", "precompute_h", "subgoals", "vae", "anchors", "policies"]


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "umaze.npz"
    dataset_lib.save(maze_dataset(ENV, trajectories=8, steps=150, seed=1), path)
    return path


def _metric_rows(run: Path) -> list[tuple]:
    with open(run / "metrics.csv", newline="") as f:
        return [
            (r["stage"], r["step"], r["global_step"], r["name"], r["value"])
            for r in csv.DictReader(f)
            if r["name"] not in ("seconds",)
        ]  # wall-clock figures differ between runs


def _same_weights(a: Path, b: Path) -> None:
    wa, wb = load_file(str(a / "weights.safetensors")), load_file(str(b / "weights.safetensors"))
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def test_cli_train_writes_a_complete_run_directory(data_file, tmp_path):
    run = tmp_path / "run"
    rc = cli_main(
        [
            "train",
            "--dataset",
            str(data_file),
            "--env",
            ENV,
            "--preset",
            "tiny",
            "--out",
            str(run),
            "--no-progress",
            "--threads",
            "1",
            "--set",
            "anchor_delta=3",
        ]
    )
    assert rc == 0
    record = json.loads((run / "config.json").read_text())
    assert record["method"] == "tdsg" and record["env"] == ENV and record["preset"] == "tiny"
    assert record["obs_dim"] == 4 and record["act_dim"] == 2
    assert record["observation_fields"] == ["x", "y", "vx", "vy"]
    assert record["config"]["anchor_delta"] == 3 and record["config"]["hidden"] == [32, 32]
    assert len(record["dataset"]["fingerprint"]) == 64 and record["dataset"]["size"] == 1200
    weights = load_file(str(run / "weights.safetensors"))
    assert {k.split(".")[0] for k in weights} >= {
        "psi",
        "vae",
        "high_actor",
        "low_actor",
        "low_q",
        "high_value",
    }
    summary = json.loads((run / "stages.json").read_text())
    # Issue 33: the machine and the numeric path the run took (tiny: the eager reference update).
    numerics = summary.pop("numerics")
    assert numerics["cpu"] == hardware.hardware()["cpu"] and numerics["torch"] == torch.__version__
    assert numerics["path"] == ("compiled" if record["config"]["fast"] else "eager") == "eager"
    assert numerics["bf16_matmul_requested"] == record["config"]["bf16_matmul"]
    assert numerics["bf16_matmul"] is False and "only the compiled path" in numerics["bf16_matmul_why"]
    assert list(summary) == sorted(STAGES) or set(summary) == set(STAGES)
    assert summary["psi"]["steps"] == 200 and summary["psi"]["steps_per_s"] > 0
    assert 0 < summary["anchors"]["count"] < 1200 and summary["anchors"]["max_member_distance"] > 0
    assert 0 <= summary["subgoals"]["states_with_candidate"] <= 1
    rows = _metric_rows(run)
    assert {r[0] for r in rows} == set(STAGES)
    assert ("psi", "200", "200", "loss") in {r[:4] for r in rows}
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    assert (run / "checkpoints" / "latest.pt").exists() and (run / "anchors.npz").exists()
    assert not [p for p in run.rglob("*.tmp")]  # atomic writes leave no temp files


def test_resume_equals_straight_run(data_file, tmp_path):
    data = dataset_lib.load(data_file)
    cfg = tdsg.config_for("tiny", ENV, anchor_delta=3.0)

    def opts(stop=None):
        return trainer.TrainOptions(
            log_every=25, checkpoint_every=40, progress=False, tensorboard=False, stop_after=stop
        )

    straight = trainer.train(tmp_path / "a", tdsg, cfg, data, ENV, "tiny", options=opts())
    # Stops inside psi (between checkpoints: steps after the last checkpoint are redone), at a stage
    # boundary (psi 200 + vae 100), then inside policies.
    b = tmp_path / "b"
    trainer.train(b, tdsg, cfg, data, ENV, "tiny", options=opts(stop=130))
    assert not (b / "weights.safetensors").exists()
    trainer.train(b, tdsg, cfg, data, ENV, "tiny", resume=True, options=opts(stop=170))
    trainer.train(b, tdsg, cfg, data, ENV, "tiny", resume=True, options=opts(stop=77))
    trainer.train(b, tdsg, cfg, data, ENV, "tiny", resume=True, options=opts())
    _same_weights(straight, b)
    assert _metric_rows(straight) == _metric_rows(b)


@pytest.mark.slow
def test_resume_after_sigkill(data_file, tmp_path):
    args = [
        "train",
        "--dataset",
        str(data_file),
        "--env",
        ENV,
        "--preset",
        "tiny",
        "--no-progress",
        "--threads",
        "1",
        "--set",
        "psi_steps=1500",
        "--set",
        "anchor_delta=3",
    ]
    code = "import sys; from tdsg_ros.cli import main; sys.exit(main(sys.argv[1:]))"
    straight = tmp_path / "straight"
    subprocess.run(
        [sys.executable, "-c", code, *args, "--out", str(straight)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *args, "--out", str(killed)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    ckpt = killed / "checkpoints" / "latest.pt"
    deadline = time.monotonic() + 240
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert ckpt.exists() and not (killed / "weights.safetensors").exists()
    subprocess.run(
        [sys.executable, "-c", code, *args, "--out", str(killed), "--resume"],
        check=True,
        capture_output=True,
        timeout=300,
    )
    _same_weights(straight, killed)


def test_clear_errors(data_file, tmp_path, capsys):
    data = dataset_lib.load(data_file)
    cfg = tdsg.config_for("tiny", ENV, psi_steps=20, vae_steps=10, rl_steps=10)
    o = trainer.TrainOptions(progress=False, tensorboard=False, log_every=5, checkpoint_every=5)
    # (--resume without a checkpoint starts from scratch: test/learning/test_run_dir.py)
    run = trainer.train(tmp_path / "r", tdsg, cfg, data, ENV, "tiny", options=o)
    with pytest.raises(FileExistsError, match="already holds a run"):
        trainer.train(run, tdsg, cfg, data, ENV, "tiny", options=o)
    other = tdsg.config_for("tiny", ENV, psi_steps=20, vae_steps=10, rl_steps=11)
    with pytest.raises(ValueError, match="different 'config'"):
        trainer.train(run, tdsg, other, data, ENV, "tiny", resume=True, options=o)
    with pytest.raises(ValueError, match="unknown method"):
        agents.agent_module("nope")
    with pytest.raises(SystemExit):
        cli_main(
            [
                "train",
                "--dataset",
                str(data_file),
                "--env",
                ENV,
                "--out",
                str(tmp_path / "x"),
                "--set",
                "no_equals_sign",
            ]
        )
    rc = cli_main(
        ["train", "--dataset", str(tmp_path / "missing.npz"), "--env", ENV, "--out", str(tmp_path / "y")]
    )
    assert rc == 2 and "missing.npz" in capsys.readouterr().err
    rc = cli_main(
        [
            "train",
            "--dataset",
            str(data_file),
            "--env",
            ENV,
            "--out",
            str(tmp_path / "z"),
            "--set",
            "no_such_field=1",
        ]
    )
    assert rc == 2 and "no_such_field" in capsys.readouterr().err
    rc = cli_main(
        ["train", "--dataset", str(data_file), "--env", "pointmaze-large", "--out", str(tmp_path / "w")]
    )
    assert rc == 2 and "recorded on 'pointmaze-umaze'" in capsys.readouterr().err
