"""The bench runner: config checks, segmented training with snapshots, tables, a real end-to-end resume."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tdsg_fixtures import saved_maze_dataset

from tdsg_learning import agents
from tdsg_learning.agents import gcbc
from tdsg_learning.data import dataset
from tdsg_learning.experiments import config, job, state, tables
from tdsg_learning.training import rundir, trainer

ENV = "pointmaze-umaze"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data_path(tmp_path_factory) -> Path:
    return saved_maze_dataset(tmp_path_factory.mktemp("data") / "umaze.npz", ENV)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bench.yaml"
    p.write_text(text)
    return p


def test_config_errors_name_the_file_and_field(tmp_path):
    with pytest.raises(ValueError, match=r"bench.yaml: missing required field 'methods'"):
        config.load_config(_write(tmp_path, "name: x\ndatasets: []\n"))
    with pytest.raises(ValueError, match=r"datasets\[0\]: missing required field 'env'"):
        config.load_config(_write(tmp_path, "methods: [gcbc]\ndatasets: [{name: a, path: a.npz}]\n"))
    with pytest.raises(ValueError, match="duplicate labels"):
        config.load_config(_write(tmp_path, "methods: [tdsg, tdsg]\ndatasets: []\n"))
    with pytest.raises(ValueError, match=r"datasets\[0\].methods: \['hiql'\] are not method labels"):
        config.load_config(
            _write(tmp_path, "methods: [gcbc]\ndatasets: [{name: a, env: e, path: p, methods: [hiql]}]\n")
        )
    with pytest.raises(ValueError, match="eval: unknown fields"):
        config.load_config(_write(tmp_path, "methods: [gcbc]\ndatasets: []\neval: {episodes: 3}\n"))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        config.load_config(tmp_path / "missing.yaml")


def test_shipped_configs_parse_and_plan_the_issue_jobs():
    root = Path(__file__).resolve().parents[2] / "configs" / "bench"
    names = {p.stem for p in root.glob("*.yaml")}
    assert {"table1", "table1-quick", "table2", "table3", "table4", "figure6"} <= names
    cfgs = {n: config.load_config(root / f"{n}.yaml") for n in names}
    quick = {j.job_id for j in config.jobs_of(cfgs["table1-quick"])}
    # The issue's table1-quick: TDSG and HIQL × 2 seeds, GC-IQL and GCBC × 1 seed on both
    # discriminating datasets, plus TDSG and HIQL on medium-navigate.
    for d in ("pointmaze-large-stitch", "pointmaze-giant-navigate"):
        assert {f"{d}/tdsg/seed0", f"{d}/tdsg/seed1", f"{d}/hiql/seed0", f"{d}/hiql/seed1"} <= quick
        assert {f"{d}/gciql/seed0", f"{d}/gcbc/seed0"} <= quick and f"{d}/gcbc/seed1" not in quick
    assert {j for j in quick if j.startswith("pointmaze-medium-navigate/")} == {
        "pointmaze-medium-navigate/tdsg/seed0",
        "pointmaze-medium-navigate/hiql/seed0",
        "pointmaze-medium-navigate/tdsg-equal-time/seed0",
    }
    assert cfgs["table1-quick"].preset == "cpu-steps"
    # The extra row: TDSG with the longer ψ and policy stages, passed to `tdsg train` as --set.
    row = next(m for m in cfgs["table1-quick"].methods if m.label == "tdsg-equal-time")
    assert row.method == "tdsg" and dict(row.overrides) == {"psi_steps": 60000, "rl_steps": 40000}
    # Stitch data gets OGBench's stitch goal mix for HIQL.
    stitch = next(d for d in cfgs["table1-quick"].datasets if d.name == "pointmaze-large-stitch")
    assert stitch.overrides_for("hiql") == {"actor_p_trajectory": 0.5, "actor_p_random": 0.5}
    assert len(config.jobs_of(cfgs["table1"])) == 6 * 7 * 3


def test_only_selects_jobs_in_the_order_named():
    from tdsg_learning.experiments import runner

    cfg = config.load_config(Path(__file__).parents[2] / "configs" / "bench" / "table1-equal-time.yaml")
    picked = [
        j.job_id for j in runner.select_jobs(cfg, "giant-navigate/gcbc/seed0,large-stitch/tdsg,gcbc/seed0")
    ]
    assert picked == [
        "pointmaze-giant-navigate/gcbc/seed0",  # first named first; a later match does not repeat it
        "pointmaze-large-stitch/tdsg/seed0",
        "pointmaze-large-stitch/tdsg/seed1",
        "pointmaze-medium-navigate/gcbc/seed0",
        "pointmaze-large-stitch/gcbc/seed0",
    ]
    assert len(runner.select_jobs(cfg, None)) == len(config.jobs_of(cfg))
    with pytest.raises(ValueError, match="no jobs match --only"):
        runner.select_jobs(cfg, "antmaze")


def test_dry_run_lists_only_the_collections_the_selected_jobs_need(tmp_path):
    from tdsg_learning.experiments import runner

    cfg = config.load_config(
        _write(
            tmp_path,
            f"""
name: t
results_root: {tmp_path / "results"}
runs_root: {tmp_path / "runs"}
methods: [gcbc]
datasets:
  - {{name: a, env: pointmaze-medium, path: {tmp_path / "a.npz"}, collect: --env pointmaze-medium}}
  - {{name: b, env: pointmaze-large, path: {tmp_path / "b.npz"}, collect: --env pointmaze-large}}
""",
        )
    )

    def cmds(d):
        return [["collect", d.name]]

    assert [x.split(":")[0] for x in runner.plan(cfg, cmds, only="b/")] == ["collect b", "b/gcbc/seed0"]
    assert [x.split(":")[0] for x in runner.plan(cfg, cmds)][:2] == ["collect a", "collect b"]


def test_snapshotted_training_equals_a_straight_run_and_snapshots_load(data_path, tmp_path):
    snaps = job.train_job("gcbc", str(data_path), ENV, "tiny", 0, tmp_path / "seg", {}, 3, 60, progress=False)
    assert [s for s, _ in snaps] == [120, 180, 200]  # every 60 steps of the stage, and its end
    cfg = gcbc.config_for("tiny", ENV)
    straight = trainer.train(tmp_path / "straight", gcbc, cfg, dataset.load(data_path), ENV, "tiny",
                             options=trainer.TrainOptions(progress=False, tensorboard=False))  # fmt: skip
    from safetensors.torch import load_file

    final = load_file(str(tmp_path / "seg" / rundir.WEIGHTS))
    ref = load_file(str(straight / rundir.WEIGHTS))
    for k in ref:
        torch.testing.assert_close(final[k], ref[k], rtol=0, atol=0)  # pausing changes nothing
    last = load_file(str(snaps[-1][1] / rundir.WEIGHTS))
    first = load_file(str(snaps[0][1] / rundir.WEIGHTS))
    assert all(torch.equal(last[k], ref[k]) for k in ref)
    assert not all(torch.equal(first[k], ref[k]) for k in ref)
    obs = np.zeros((3, 4), np.float32)
    assert agents.load_policy(snaps[0][1]).act(obs, obs).shape == (3, 2)
    # Called again, nothing is retrained (the snapshots are reused as they are).
    mtime = (tmp_path / "seg" / rundir.WEIGHTS).stat().st_mtime_ns
    again = job.train_job("gcbc", str(data_path), ENV, "tiny", 0, tmp_path / "seg", {}, 3, 60, progress=False)
    assert again == snaps and (tmp_path / "seg" / rundir.WEIGHTS).stat().st_mtime_ns == mtime


def test_tables_are_mean_and_std_over_seeds(tmp_path):
    cfg = config.load_config(
        _write(
            tmp_path,
            f"name: t\nresults_root: {tmp_path}\n"
            "methods: [{label: a, method: gcbc, seeds: [0, 1, 2]}, {label: b, method: hiql, seeds: [0]}]\n"
            "datasets: [{name: d1, env: pointmaze-umaze, path: x.npz}]\n",
        )
    )
    paths = state.paths_of(cfg)
    suite = {0: 0.2, 1: 0.6, 2: 0.7}
    jobs = {}
    for seed, v in suite.items():
        jobs[f"d1/a/seed{seed}"] = {"job": f"d1/a/seed{seed}", "dataset": "d1", "label": "a", "method": "a",
                                     "seed": seed, "suite": v, "random": 1 - v}  # fmt: skip
    jobs["d1/b/seed0"] = {"job": "d1/b/seed0", "dataset": "d1", "label": "b", "method": "b", "seed": 0,
                          "suite": 0.5, "random": 0.25}  # fmt: skip
    paths.root.mkdir(parents=True)
    (paths.root / "state.json").write_text(json.dumps({"sessions": [], "jobs": jobs}))
    out = tables.write_tables(cfg, paths, "tdsg bench t.yaml")
    rows = list(csv.DictReader(open(out["csv"])))
    a = next(r for r in rows if r["method"] == "a")
    vals = np.array(list(suite.values()))
    assert float(a["suite_mean"]) == pytest.approx(vals.mean(), abs=1e-4)
    assert float(a["suite_std"]) == pytest.approx(vals.std(ddof=1), abs=1e-4)
    assert float(a["random_mean"]) == pytest.approx((1 - vals).mean(), abs=1e-4)
    b = next(r for r in rows if r["method"] == "b")
    assert (float(b["suite_mean"]), float(b["suite_std"]), b["seeds_done"]) == (0.5, 0.0, "1")
    md = out["md"].read_text()
    assert f"| d1 | a | 3/3 | {100 * vals.mean():.1f} ± {100 * vals.std(ddof=1):.1f} |" in md
    assert "tdsg bench t.yaml" in md and out["png"].stat().st_size > 5000


def test_bench_end_to_end_and_resume(data_path, tmp_path):
    cfg_path = _write(
        tmp_path,
        f"""
name: e2e
preset: tiny
results_root: {tmp_path / "results"}
parallel: 1
datasets:
  - {{name: umaze, env: {ENV}, path: {data_path}}}
methods:
  - {{method: gcbc, seeds: [0]}}
eval: {{evaluations: 2, table_last: 2, snapshot_every: 100, suite_episodes: 1, random_pairs: 2}}
""",
    )
    cmd = [sys.executable, "-m", "tdsg_ros.cli", "bench", str(cfg_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    root = tmp_path / "results" / "e2e"
    evals = root / "evals" / "umaze" / "gcbc" / "seed0"
    per_step = {
        (step, ts): json.loads((evals / f"step{step}-{ts}.json").read_text())["success"]
        for step in (100, 200)
        for ts in ("suite", "random")
    }
    row = next(csv.DictReader(open(root / "table.csv")))
    assert float(row["suite_mean"]) == pytest.approx(
        np.mean([per_step[100, "suite"], per_step[200, "suite"]]), abs=1e-4
    )
    assert float(row["random_mean"]) == pytest.approx(
        np.mean([per_step[100, "random"], per_step[200, "random"]]), abs=1e-4
    )
    run = root / "runs" / "umaze" / "gcbc" / "seed0"
    assert (run / "videos" / f"{ENV}-task1.gif").exists() is False  # videos belong to the evaluated snapshot
    assert list((run / "snapshots" / "step_200" / "videos").glob("*.gif"))
    assert (root / "curves" / "umaze__gcbc__seed0.png").exists() and (root / "table.png").exists()
    md = (root / "table.md").read_text()
    assert "| umaze | gcbc | 1/1 |" in md
    # Issue 33: the run's own numerics record (tiny preset: the eager update, so bf16 is off).
    assert "- numerics: CPU " in md and "torch " in md and "eager update, bf16 matmuls off" in md
    # Second call: everything is done, so nothing trains or evaluates again.
    mtime = (evals / "step200-suite.json").stat().st_mtime_ns
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert (evals / "step200-suite.json").stat().st_mtime_ns == mtime
    state = json.loads((root / "state.json").read_text())
    assert len(state["sessions"]) == 2 and state["jobs"]["umaze/gcbc/seed0"]["train_s"] == 0.0
    # A fresh checkout of committed results (state.json + evals/, no run directories): the finished
    # job is kept, not trained again, and the table is rebuilt from it.
    import shutil

    shutil.rmtree(root / "runs")
    third = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert third.returncode == 0, third.stderr[-3000:]
    assert "1 job(s) finished in an earlier session" in third.stderr
    assert not (root / "runs" / "umaze" / "gcbc" / "seed0").exists()
    assert (evals / "step200-suite.json").stat().st_mtime_ns == mtime
    md = (root / "table.md").read_text()
    assert "| umaze | gcbc | 1/1 |" in md and "- numerics: not recorded (no run directory" in md


def test_state_updates_from_two_processes_are_not_lost(tmp_path):
    """Two bench processes on one results root (a `--only` retry beside the main run) both count."""
    import subprocess
    import sys

    code = (
        "import sys; from pathlib import Path; from tdsg_learning.experiments import state as E\n"
        "root = Path(sys.argv[1]); tag = sys.argv[2]\n"
        "for i in range(100):\n"
        "    E.update_state(root, lambda s: s['jobs'].__setitem__(f'{tag}{i}', i))\n"
    )
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path), tag]) for tag in ("a", "b")]
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    state = json.loads((tmp_path / "state.json").read_text())
    assert len(state["jobs"]) == 200


def test_wall_clock_spans_sessions_and_counts_overlapping_jobs():
    from tdsg_learning.experiments.tables import wall_clock

    sessions = [
        {"start": "2026-01-01T00:00:00Z", "wall_s": 0.0, "parallel": 1},  # killed: never closed
        {"start": "2026-01-01T01:00:00Z", "wall_s": 600.0, "parallel": 1},
    ]
    t0 = 1767225600.0  # 2026-01-01T00:00:00Z
    jobs = [
        {"started_at": t0 + 3600, "finished_at": t0 + 4000},
        {"started_at": t0 + 3700, "finished_at": t0 + 5000},  # overlaps the first: 2 at once
        {"started_at": t0 + 5000, "finished_at": t0 + 5400},  # starts as the second ends
        {"suite": 1.0},  # recorded before jobs were timestamped
    ]
    elapsed, most = wall_clock(sessions, jobs)
    assert elapsed == 5400.0
    assert most == 2
    assert wall_clock([], []) == (0.0, 1)


def test_suite_swing_is_the_spread_of_the_last_evaluations():
    from tdsg_learning.experiments.tables import suite_swing

    r = {"evaluations": {"suite": [{"success": x} for x in (0.2, 0.9, 0.7, 0.8)]}}
    assert suite_swing(r, 3) == pytest.approx(0.2)  # 0.9, 0.7, 0.8: the first one is not among them
    assert suite_swing(r, 4) == pytest.approx(0.7)
    assert math.isnan(suite_swing({"evaluations": {"suite": [{"success": 1.0}]}}, 3))


def test_jobs_are_attributed_to_the_cpu_of_their_session():
    from tdsg_learning.experiments.tables import _hardware_lines, job_cpu

    sessions = [
        {"start": "2026-01-01T00:00:00Z", "hardware": {"cpu": "Intel Xeon"}},
        {"start": "2026-01-02T00:00:00Z", "hardware": {"cpu": "AMD EPYC"}},
    ]
    t0 = 1767225600.0  # 2026-01-01T00:00:00Z
    assert job_cpu(sessions, {"started_at": t0 + 10}) == "Intel Xeon"
    assert job_cpu(sessions, {"started_at": t0 + 86400 + 10}) == "AMD EPYC"
    assert job_cpu(sessions, {"suite": 1.0}) == "?"  # from before jobs were timestamped
    assert _hardware_lines({"a": "Intel Xeon", "b": "Intel Xeon"}) == []
    lines = _hardware_lines({"b": "AMD EPYC", "a": "Intel Xeon", "c": "AMD EPYC"})
    assert "different CPUs" in lines[0]
    assert lines[1:] == ["  - AMD EPYC: 2 job(s): `b`, `c`", "  - Intel Xeon: 1 job(s): `a`"]


def _bfs_cells(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> int:
    """Reference 4-neighbour BFS on the free-cell mask, independent of MazeGeometry."""
    from collections import deque

    seen = {start: 0}
    todo = deque([start])
    while todo:
        r, c = todo.popleft()
        if (r, c) == goal:
            return seen[(r, c)]
        for n in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if 0 <= n[0] < free.shape[0] and 0 <= n[1] < free.shape[1] and free[n] and n not in seen:
                seen[n] = seen[(r, c)] + 1
                todo.append(n)
    raise AssertionError(f"{goal} unreachable from {start}")


def test_random_success_by_bfs_distance(tmp_path):
    from tdsg_learning.envs import maze, tasks

    cfg = config.load_config(
        _write(
            tmp_path,
            f"name: t\nresults_root: {tmp_path}\nmethods: [{{label: a, method: gcbc, seeds: [0, 1]}}]\n"
            "datasets: [{name: d1, env: pointmaze-large, path: x.npz}]\neval: {table_last: 2}\n",
        )
    )
    paths = state.paths_of(cfg)
    pairs = tasks.random_pairs("pointmaze-large", n=40, seed=3)
    free = maze.geometry("large").free_mask
    rng = np.random.default_rng(0)
    want_wins, want_n = [0, 0, 0], [0, 0, 0]
    jobs = {}
    for seed in (0, 1):
        edir = paths.root / "evals" / "d1" / "a" / f"seed{seed}"
        edir.mkdir(parents=True)
        steps = [100, 200, 300]  # only the last 2 count
        for step in steps:
            wins = rng.integers(0, 2, size=len(pairs))
            per_task = {
                str(t.task_id): {
                    "start_cell": list(t.start_cell),
                    "goal_cell": list(t.goal_cell),
                    "episodes": 1,
                    "successes": int(w),
                }  # fmt: skip
                for t, w in zip(pairs, wins, strict=True)
            }
            (edir / f"step{step}-random.json").write_text(json.dumps({"per_task": per_task}))
            if step == steps[0]:
                continue
            for t, w in zip(pairs, wins, strict=True):
                dist = _bfs_cells(free, tuple(t.start_cell), tuple(t.goal_cell))
                b = 0 if dist < 10 else 1 if dist < 15 else 2
                want_wins[b] += int(w)
                want_n[b] += 1
        for step in steps:  # suite: task k succeeds in k of 5 episodes at every evaluation
            per_task = {str(k): {"episodes": 5, "successes": k} for k in range(1, 6)}
            (edir / f"step{step}-suite.json").write_text(json.dumps({"per_task": per_task}))
        jobs[f"d1/a/seed{seed}"] = {"job": f"d1/a/seed{seed}", "dataset": "d1", "label": "a", "method": "a",
                                     "seed": seed, "suite": 0.5, "random": 0.5,
                                     "evaluations": {ts: [{"step": s} for s in steps]
                                                     for ts in ("random", "suite")}}  # fmt: skip
    (paths.root / "state.json").write_text(json.dumps({"sessions": [], "jobs": jobs}))
    assert min(want_n) > 0  # every bin is exercised
    md = tables.write_tables(cfg, paths, "tdsg bench t.yaml")["md"].read_text()
    row = next(line for line in md.splitlines() if line.startswith("| d1 | a | ") and "(" in line)
    got = row.strip("|").split("|")[2:]
    want = [f"{100 * w / n:.0f} ({n})" for w, n in zip(want_wins, want_n, strict=True)]
    assert [c.strip() for c in got] == want
    assert "| 6-9 cells | 10-14 cells | ≥15 cells |" in md
    # 2 seeds × the last 2 evaluations × 5 episodes = 20 episodes per task.
    assert "| d1 | a | 20 (20) | 40 (20) | 60 (20) | 80 (20) | 100 (20) |" in md


def test_main_table_shows_the_pooled_wilson_interval(tmp_path):
    """2 seeds × the last 2 evaluations × 5 tasks × 5 episodes: 60 of 100 suite episodes succeed."""
    test_random_success_by_bfs_distance(tmp_path)
    cfg = config.load_config(tmp_path / "bench.yaml")
    md = (state.paths_of(cfg).root / "table.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| d1 | a | 2/2 |"))
    # Wilson 95% for 60/100 by hand: centre (0.6 + z²/200) / (1 + z²/100), half-width
    # z·sqrt(0.24/100 + z²/40000) / (1 + z²/100) with z = 1.96: [0.502, 0.691].
    z = 1.959964
    centre = (0.6 + z * z / 200) / (1 + z * z / 100)
    half = z * np.sqrt(0.24 / 100 + z * z / 40000) / (1 + z * z / 100)
    assert f"50.0 ± 0.0 [{100 * (centre - half):.0f}–{100 * (centre + half):.0f}]" in row


def test_far_set_only_where_the_maze_has_far_pairs(tmp_path):
    from tdsg_learning.experiments import runner

    one = "name: t\nmethods: [gcbc]\ndatasets: [{name: d, env: pointmaze-umaze, path: x.npz}]\n"
    cfg = config.load_config(_write(tmp_path, one + "eval: {far_pairs: 100}\n"))
    assert runner.task_sets_of(cfg, "pointmaze-large") == ["suite", "random", "far"]
    assert runner.task_sets_of(cfg, "pointmaze-medium") == ["suite", "random"]  # its longest BFS path is 11
    no_far = config.load_config(_write(tmp_path, one))
    assert runner.task_sets_of(no_far, "pointmaze-giant") == ["suite", "random"]


def test_tables_name_the_cpu_and_numeric_path_of_every_job(tmp_path):
    """Issue 33: table.md names the CPU's bf16 units and each job's numeric path (from its run's
    stages.json), runs.csv carries it per job; jobs whose run kept no record say so."""
    from types import SimpleNamespace

    from tdsg_learning.util import hardware

    cfg = config.load_config(
        _write(
            tmp_path,
            f"name: t\nresults_root: {tmp_path}\n"
            "methods: [{label: a, method: gcbc, seeds: [0, 1]}, {label: b, method: hiql, seeds: [0]}]\n"
            "datasets: [{name: d1, env: pointmaze-umaze, path: x.npz}]\n",
        )
    )
    paths = state.paths_of(cfg)
    jobs = {j.job_id: j for j in config.jobs_of(cfg)}
    results = {jid: {"job": jid, "dataset": "d1", "label": j.method.label, "method": j.method.method,
                     "seed": j.seed, "suite": 0.5, "random": 0.5} for jid, j in jobs.items()}  # fmt: skip
    compiled = hardware.numerics(SimpleNamespace(fast=True, bf16_matmul=True))
    for jid in ("d1/a/seed0", "d1/a/seed1"):  # the third job's run directory is gone (committed results)
        run = paths.run_dir(jobs[jid])
        run.mkdir(parents=True)
        (run / "stages.json").write_text(json.dumps({"psi": {"kind": "gradient"}, "numerics": compiled}))
    paths.root.mkdir(parents=True, exist_ok=True)
    session = {"start": "2026-01-01T00:00:00Z", "hardware": hardware.hardware()}
    (paths.root / "state.json").write_text(json.dumps({"sessions": [session], "jobs": results}))
    out = tables.write_tables(cfg, paths, "tdsg bench t.yaml")
    md = out["md"].read_text()
    units = ", ".join(hardware.cpu_bf16_units()) or "none"
    cpu = hardware.hardware()["cpu"]
    assert f"{cpu}, {os.cpu_count()} cores, bf16 units: {units}, torch {torch.__version__}" in md
    assert "- numerics differ between jobs" in md
    assert f"  - {hardware.describe(compiled)}: 2 job(s): `d1/a/seed0`, `d1/a/seed1`" in md
    assert f"  - {hardware.describe(None)}: 1 job(s): `d1/b/seed0`" in md
    runs = {(r["label"], r["seed"]): r for r in csv.DictReader(open(out["runs"]))}
    assert runs["a", "0"]["numerics"] == runs["a", "1"]["numerics"] == hardware.describe(compiled)
    assert runs["b", "0"]["numerics"] == hardware.describe(None)
