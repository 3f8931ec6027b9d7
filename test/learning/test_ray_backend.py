"""`tdsg bench --backend ray` on a local Ray cluster: the same table as the local backend, and a job
whose worker is killed mid-training is retried from its checkpoint and ends where an uninterrupted
run ends."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import threading
import time
from pathlib import Path

import pytest
from tdsg_fixtures import saved_maze_dataset

from tdsg_learning.experiments import config, runner
from tdsg_learning.experiments.job import train_done
from tdsg_learning.training import rundir

ray = pytest.importorskip("ray", reason="Ray is an optional dependency (make setup-cluster)")

ENV = "pointmaze-umaze"
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data_path(tmp_path_factory) -> Path:
    return saved_maze_dataset(tmp_path_factory.mktemp("data") / "umaze.npz", ENV)


@pytest.fixture(scope="module")
def local_ray():
    from tdsg_learning.experiments.ray_backend import WORKER_NICENESS

    before = os.environ.get(WORKER_NICENESS)
    os.environ[WORKER_NICENESS] = "0"  # as ray_backend starts its own instance
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()
    if before is None:
        os.environ.pop(WORKER_NICENESS, None)
    else:
        os.environ[WORKER_NICENESS] = before


def _config(tmp_path: Path, data: Path, name: str, methods: str) -> config.BenchConfig:
    p = tmp_path / f"{name}.yaml"
    p.write_text(
        f"""
name: {name}
preset: tiny
results_root: {tmp_path / "results"}
parallel: 2
datasets:
  - {{name: umaze, env: {ENV}, path: {data}}}
methods:
{methods}
eval: {{evaluations: 2, table_last: 2, snapshot_every: 100, suite_episodes: 1, random_pairs: 3,
       render: false}}
"""
    )
    return config.load_config(p)


def _numbers(root: Path) -> list[dict[str, str]]:
    """runs.csv without its clock columns: what the table says about the methods."""
    rows = list(csv.DictReader(open(root / "runs.csv")))
    clocks = re.compile(r"_s(_|$)|wall")  # train_s_total, eval_s_total, wall_s ...
    return [{k: v for k, v in r.items() if not clocks.search(k)} for r in rows]


def _no_datasets(_d):
    raise AssertionError("the dataset exists; nothing should be collected")


def test_ray_backend_gives_the_local_table(tmp_path, data_path, local_ray):
    methods = "  - {method: gcbc, seeds: [0, 1]}\n  - {method: hiql, seeds: [0]}"
    local = runner.run(_config(tmp_path, data_path, "local", methods), _no_datasets, show_progress=False)
    on_ray = runner.run(
        _config(tmp_path, data_path, "onray", methods), _no_datasets, show_progress=False, backend="ray"
    )
    assert not local["errors"] and not on_ray["errors"], (local["errors"], on_ray["errors"])
    a, b = _numbers(Path(local["root"])), _numbers(Path(on_ray["root"]))
    assert len(a) == 3 and [r["suite"] for r in a] == [r["suite"] for r in b] and a == b
    state = json.loads((Path(on_ray["root"]) / "state.json").read_text())
    assert state["sessions"][-1]["backend"] == "ray" and len(state["jobs"]) == 3
    # A finished job is never rerun: a second Ray call trains and evaluates nothing.
    evals = Path(on_ray["root"]) / "evals" / "umaze" / "gcbc" / "seed0" / "step200-suite.json"
    mtime = evals.stat().st_mtime_ns
    again = runner.run(
        _config(tmp_path, data_path, "onray", methods), _no_datasets, show_progress=False, backend="ray"
    )
    assert not again["errors"] and evals.stat().st_mtime_ns == mtime


def _train_process(run_dir: Path) -> tuple[int, int] | None:
    """(pid, parent pid) of the bench training subprocess writing `run_dir`, from /proc."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if b"train-job" in cmd and str(run_dir).encode() in cmd:
            return int(d.name), int(stat.rsplit(")", 1)[1].split()[1])
    return None


def test_a_killed_worker_is_retried_and_loses_nothing(tmp_path, data_path, local_ray):
    from safetensors.torch import load_file

    methods = "  - {method: gcbc, seeds: [0], overrides: {steps: 2500}}"
    cfg = _config(tmp_path, data_path, "killed", methods)
    run_dir = runner.paths_of(cfg).run_dir(runner.jobs_of(cfg)[0])
    killed: dict[str, int] = {}

    def kill_the_worker_after_a_checkpoint() -> None:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not killed:
            proc = _train_process(run_dir)
            if proc and (run_dir / rundir.CHECKPOINTS / rundir.LATEST).exists() and not train_done(run_dir):
                os.kill(proc[1], signal.SIGKILL)  # the Ray worker running the job
                killed.update(trainer=proc[0], worker=proc[1])
            time.sleep(0.05)

    killer = threading.Thread(target=kill_the_worker_after_a_checkpoint, daemon=True)
    killer.start()
    out = runner.run(cfg, _no_datasets, show_progress=False, backend="ray")
    killer.join(timeout=5)
    assert killed, "the job finished before a checkpoint could be caught mid-run"
    assert not out["errors"], out["errors"]
    log = runner.paths_of(cfg).log(runner.jobs_of(cfg)[0], "train").read_text()
    assert log.count("train-job") == 2, "the retried task did not start the training again"
    assert _train_process(run_dir) is None, "the killed worker's trainer outlived it"
    # Resumed from the checkpoint: the same weights and numbers as one uninterrupted local run.
    ref_cfg = _config(tmp_path, data_path, "straight", methods)
    straight = runner.run(ref_cfg, _no_datasets, show_progress=False)
    ref_dir = runner.paths_of(ref_cfg).run_dir(runner.jobs_of(ref_cfg)[0])
    got, ref = load_file(run_dir / rundir.WEIGHTS), load_file(ref_dir / rundir.WEIGHTS)
    assert got.keys() == ref.keys() and all((got[k] == ref[k]).all() for k in got)
    assert _numbers(Path(out["root"])) == _numbers(Path(straight["root"]))


def test_cli_names_the_missing_address_use(tmp_path, data_path):
    import subprocess
    import sys

    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"methods: [gcbc]\ndatasets: [{{name: a, env: {ENV}, path: {data_path}}}]\n")
    done = subprocess.run(
        [sys.executable, "-m", "tdsg_ros.cli", "bench", str(cfg), "--address", "auto"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2 and "--address needs --backend ray" in done.stderr
