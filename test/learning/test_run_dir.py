"""Run directories (issue 13): a directory is a run once its first checkpoint exists; file modes.

A start that ended before its first checkpoint (`TrainOptions(stop_after=0)` stops there as
if killed: config.json and metrics.csv written, no checkpoint) must neither block a plain rerun
("already holds a run") nor --resume ("no checkpoint"): the rerun starts over, --resume starts
from scratch, each saying so in one line, and both end with the weights of a straight run.
"""

from __future__ import annotations

import csv
import os
import stat
from pathlib import Path

import pytest
from cli_harness import error_line, run_cli

from tdsg_learning.agents import tdsg
from tdsg_learning.data import dataset as ds
from tdsg_learning.training import rundir, trainer

ENV = "pointmaze-medium"
SMALL = [f"--set={kv}" for kv in ("psi_steps=20", "vae_steps=10", "rl_steps=20", "anchor_delta=3.0")]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    from tdsg_ros.bag.collect import CollectConfig, collect
    from tdsg_ros.bag.convert import convert

    root = tmp_path_factory.mktemp("rundir")
    old = os.umask(0o022)  # the file-mode test expects what a plain open() gives under umask 022
    try:
        collect(CollectConfig(env=ENV, steps=400, episode_steps=200, seed=3), root / "bag")
        convert(root / "bag", root / "data.npz")
    finally:
        os.umask(old)
    return root / "data.npz"


def _train(out: Path, data: Path, *extra: str):
    return run_cli("train", "--dataset", str(data), "--env", ENV, "--preset", "tiny", "--out", str(out),
                   "--no-progress", "--threads", "1", *SMALL, *extra)  # fmt: skip


def _crashed_start(out: Path, data: Path) -> None:
    cfg = tdsg.config_for("tiny", ENV, psi_steps=20, vae_steps=10, rl_steps=20, anchor_delta=3.0)
    opts = trainer.TrainOptions(progress=False, tensorboard=True, stop_after=0)
    trainer.train(out, tdsg, cfg, ds.load(data), ENV, "tiny", options=opts, dataset_path=str(data))
    assert (out / rundir.CONFIG).exists() and (out / rundir.METRICS).exists()
    assert not rundir.run_started(out)


def _metric_rows(run: Path) -> list[tuple[str, ...]]:
    with open(run / rundir.METRICS, newline="") as f:
        # Values of timings ("seconds") differ between runs; losses are equal, but the rows are the point.
        return [(r["stage"], r["step"], r["name"]) for r in csv.DictReader(f)]


def test_a_crashed_start_is_redone_by_a_rerun_and_by_resume(data: Path, tmp_path: Path) -> None:
    from safetensors.torch import load_file

    straight = tmp_path / "straight"
    assert _train(straight, data).returncode == 0
    for how in ("rerun", "resume"):
        out = tmp_path / how
        _crashed_start(out, data)
        proc = _train(out, data, *(["--resume"] if how == "resume" else []))
        assert proc.returncode == 0, proc.stderr
        line = (
            "has no checkpoint yet; starting from scratch"
            if how == "resume"
            else "an earlier start ended before its first checkpoint; starting over"
        )
        assert f"{out}: {line}" in proc.stderr or f"--resume: {out} {line}" in proc.stderr, proc.stderr
        a, b = load_file(str(straight / rundir.WEIGHTS)), load_file(str(out / rundir.WEIGHTS))
        assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a), how
        assert _metric_rows(out) == _metric_rows(straight), how  # no rows left over from the crashed start
        # Now it is a run: a plain rerun refuses, naming the directory.
        error_line(_train(out, data), 2, rf"{out} already holds a run \(use --resume")


def test_resume_without_a_directory_starts_from_scratch_and_finished_weights_are_kept(
    data: Path, tmp_path: Path
) -> None:
    out = tmp_path / "fresh"
    proc = _train(out, data, "--resume")
    assert proc.returncode == 0 and f"--resume: {out} has no checkpoint yet" in proc.stderr
    # Weights but no checkpoint (checkpoints/ deleted by hand): never overwritten silently.
    (out / rundir.CHECKPOINTS / rundir.LATEST).unlink()
    weights = (out / rundir.WEIGHTS).read_bytes()
    for extra in ([], ["--resume"]):
        error_line(_train(out, data, *extra), 2, rf"{out} already holds a finished run")
    assert (out / rundir.WEIGHTS).read_bytes() == weights


def test_every_output_file_is_mode_0644(data: Path, tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        run = tmp_path / "run"
        assert _train(run, data).returncode == 0
        proc = run_cli("eval", str(run), "--episodes", "1", "--max-steps", "30", "--workers", "1")
        assert proc.returncode == 0, proc.stderr
    finally:
        os.umask(old)
    files = [p for root in (data.parent / "bag", run) for p in root.rglob("*") if p.is_file()] + [data]
    names = {p.name for p in files}
    for expected in ("bag.mcap", "metadata.yaml", "tdsg.json", "config.json", "metrics.csv", "stages.json",
                     "latest.pt", "weights.safetensors", "anchors.npz", "eval.json", "data.npz"):  # fmt: skip
        assert expected in names, expected
    assert any(p.suffix == ".gif" for p in files) and any(p.suffix == ".png" for p in files)
    modes = {str(p): oct(stat.S_IMODE(p.stat().st_mode)) for p in files}
    assert {m for m in modes.values()} == {"0o644"}, {p: m for p, m in modes.items() if m != "0o644"}
