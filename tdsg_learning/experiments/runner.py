"""`tdsg bench CONFIG`: datasets × methods × seeds, trained and evaluated, summarised in a table.

A bench config (YAML, see configs/bench/) names the datasets (collected with
`tdsg collect` when the file is missing), the methods (each row a method plus
config overrides and its seeds), the preset, and the evaluation protocol.
Every step of every job leaves a file behind when it completes, so a
stopped run resumes where it stopped: a collected dataset, a trained run
(`tdsg train` resumes from its own checkpoints), one JSON per checkpoint
evaluation. The runner itself only orchestrates subprocesses (`tdsg collect`,
`tdsg train`, `tdsg eval`): each job gets its own process and thread budget,
and a crash in one job leaves the others running.

Independent jobs run side by side: with `parallel: auto` the runner starts
one single-threaded job per CPU core (on 2 cores, two 1-thread trainings
finish sooner than two 2-thread trainings one after the other, because
small-batch MLP updates do not scale to 2 threads).

Outputs under `results/<name>/`: `table.md`, `table.csv` (mean ± std over
seeds of each run's mean over its last K evaluations, on the suite and on
the random pairs), `runs.csv` (one row per seed), `table.png` (bar chart),
`curves/*.png` (learning curves), `logs/` (one log per subprocess),
`state.json` (sessions and wall-clock time used).
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import io
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.util import atomic

TASK_SETS = ("suite", "random")


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset of the bench."""

    name: str  # row label, e.g. pointmaze-large-stitch
    env: str  # evaluation env, e.g. pointmaze-large
    path: str  # dataset file (relative paths are relative to the working directory)
    collect: tuple[str, ...] = ()  # `tdsg collect` arguments used when `path` does not exist
    methods: tuple[str, ...] = ()  # method labels to run on it (empty: all)
    overrides: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()  # per base method: config overrides
    seeds: tuple[int, ...] = ()  # restrict every method row to these seeds here (empty: the rows' seeds)

    def overrides_for(self, method: str) -> dict[str, Any]:
        """Config overrides this dataset asks of `method` (e.g. OGBench's stitch goal mix)."""
        return dict(dict(self.overrides).get(method, ()))


@dataclass(frozen=True)
class MethodSpec:
    """One row of the table: a method with its config overrides."""

    label: str  # row label, unique in the config (e.g. tdsg-d15)
    method: str  # `tdsg train --method`
    seeds: tuple[int, ...]  # training seeds
    overrides: tuple[tuple[str, Any], ...] = ()  # `--set key=value` for tdsg train


@dataclass(frozen=True)
class EvalSpec:
    """Evaluation protocol of the bench."""

    evaluations: int = (
        3  # snapshots evaluated per run: the final one and every `snapshot_every` steps before it
    )
    table_last: int = 3  # the table averages the last this-many evaluations of each run
    snapshot_every: int = 0  # training steps between snapshots (0: the preset's checkpoint_every)
    suite_episodes: int = 10  # episodes per suite task
    random_pairs: int = 50  # held-out random (start, goal) pairs, one episode each
    workers: int = 1  # eval worker processes per job (jobs already run side by side)
    seed: int = 0  # seed of the random pairs and of the reset noise
    render: bool = True  # GIFs + Figure-4 plot for the final checkpoint's suite evaluation


@dataclass
class BenchConfig:
    """A parsed bench YAML."""

    name: str  # results/<name>/
    preset: str  # `tdsg train --preset`
    datasets: list[DatasetSpec]
    methods: list[MethodSpec]
    eval: EvalSpec
    parallel: int | str = "auto"  # jobs side by side; "auto" = one single-threaded job per core
    threads: int = 1  # torch/OMP threads per job
    train_args: tuple[str, ...] = ()  # extra `tdsg train` arguments for every job
    description: str = ""  # one paragraph shown at the top of table.md
    results_root: str = "results"  # parent of results/<name>/
    runs_root: str = ""  # where run directories go; default results/<name>/runs
    source: str = ""  # path of the YAML file


@dataclass(frozen=True)
class Job:
    """One training run and its evaluations."""

    dataset: DatasetSpec
    method: MethodSpec
    seed: int

    @property
    def job_id(self) -> str:
        return f"{self.dataset.name}/{self.method.label}/seed{self.seed}"


def _require(d: dict, key: str, where: str) -> Any:
    if key not in d:
        raise ValueError(f"{where}: missing required field '{key}'")
    return d[key]


def load_config(path: str | Path) -> BenchConfig:
    """Parse and check a bench YAML; errors name the file and the field."""
    import yaml

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bench config {path} does not exist")
    raw = yaml.safe_load(path.read_text())
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    where = str(path)
    seeds_default = tuple(int(s) for s in raw.get("seeds", [0]))
    methods: list[MethodSpec] = []
    for i, m in enumerate(_require(raw, "methods", where)):
        if isinstance(m, str):
            m = {"method": m}
        mw = f"{where}: methods[{i}]"
        method = str(_require(m, "method", mw))
        overrides = m.get("overrides") or {}
        if not isinstance(overrides, dict):
            raise ValueError(f"{mw}.overrides: expected a mapping key: value")
        methods.append(
            MethodSpec(
                label=str(m.get("label", method)),
                method=method,
                seeds=tuple(int(s) for s in m.get("seeds", seeds_default)),
                overrides=tuple(sorted(overrides.items())),
            )
        )
    labels = [m.label for m in methods]
    dup = {x for x in labels if labels.count(x) > 1}
    if dup:
        raise ValueError(f"{where}: methods: duplicate labels {sorted(dup)} (give each row a 'label')")
    datasets: list[DatasetSpec] = []
    for i, d in enumerate(_require(raw, "datasets", where)):
        dw = f"{where}: datasets[{i}]"
        only = tuple(str(x) for x in d.get("methods", []))
        unknown = set(only) - set(labels)
        if unknown:
            raise ValueError(f"{dw}.methods: {sorted(unknown)} are not method labels of this config {labels}")
        collect = d.get("collect", [])
        if isinstance(collect, str):
            collect = shlex.split(collect)
        d_over = d.get("overrides") or {}
        if not isinstance(d_over, dict) or not all(isinstance(v, dict) for v in d_over.values()):
            raise ValueError(f"{dw}.overrides: expected a mapping method: {{key: value}}")
        datasets.append(
            DatasetSpec(
                name=str(_require(d, "name", dw)),
                env=str(_require(d, "env", dw)),
                path=str(_require(d, "path", dw)),
                collect=tuple(str(x) for x in collect),
                methods=only,
                overrides=tuple(sorted((str(m), tuple(sorted(o.items()))) for m, o in d_over.items())),
                seeds=tuple(int(x) for x in d.get("seeds", [])),
            )
        )
    ev = raw.get("eval", {}) or {}
    known = set(EvalSpec.__dataclass_fields__)
    bad = set(ev) - known
    if bad:
        raise ValueError(f"{where}: eval: unknown fields {sorted(bad)} (known: {sorted(known)})")
    parallel = raw.get("parallel", "auto")
    if parallel != "auto" and (not isinstance(parallel, int) or parallel < 1):
        raise ValueError(f"{where}: parallel must be 'auto' or a positive integer, got {parallel!r}")
    train_args = raw.get("train_args", [])
    if isinstance(train_args, str):
        train_args = shlex.split(train_args)
    return BenchConfig(
        name=str(raw.get("name", path.stem)),
        preset=str(raw.get("preset", "cpu")),
        datasets=datasets,
        methods=methods,
        eval=EvalSpec(**ev),
        parallel=parallel,
        threads=int(raw.get("threads", 1)),
        train_args=tuple(str(x) for x in train_args),
        description=str(raw.get("description", "")).strip(),
        results_root=str(raw.get("results_root", "results")),
        runs_root=str(raw.get("runs_root", "")),
        source=str(path),
    )


def jobs_of(cfg: BenchConfig) -> list[Job]:
    """All (dataset, method row, seed) jobs, datasets outermost."""
    out = []
    for d in cfg.datasets:
        for m in cfg.methods:
            if d.methods and m.label not in d.methods:
                continue
            for s in m.seeds:
                if not d.seeds or s in d.seeds:
                    out.append(Job(d, m, s))
    return out


def parallel_jobs(cfg: BenchConfig, n_jobs: int) -> int:
    if cfg.parallel == "auto":
        return max(1, min(n_jobs, (os.cpu_count() or 1) // max(1, cfg.threads)))
    return max(1, min(n_jobs, int(cfg.parallel)))


# --------------------------------------------------------------------------- paths and state


@dataclass
class Paths:
    """Where a bench writes."""

    root: Path  # results/<name>
    runs: Path  # run directories

    def run_dir(self, job: Job) -> Path:
        return self.runs / job.dataset.name / job.method.label / f"seed{job.seed}"

    def eval_dir(self, job: Job) -> Path:
        return self.root / "evals" / job.dataset.name / job.method.label / f"seed{job.seed}"

    def log(self, job: Job | None, what: str) -> Path:
        name = what if job is None else f"{job.job_id.replace('/', '__')}__{what}"
        return self.root / "logs" / f"{name}.log"


def paths_of(cfg: BenchConfig) -> Paths:
    root = Path(cfg.results_root) / cfg.name
    runs = Path(cfg.runs_root) / cfg.name if cfg.runs_root else root / "runs"
    return Paths(root, runs)


_STATE_LOCK = threading.Lock()


def _update_state(root: Path, fn) -> dict:
    """Read-modify-write state.json under a thread lock and a file lock (two `tdsg bench` runs of
    one config, e.g. an `--only` retry beside the main run, must not drop each other's jobs)."""
    import fcntl

    with _STATE_LOCK, open(root / ".state.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        p = root / "state.json"
        state = json.loads(p.read_text()) if p.exists() else {"sessions": [], "jobs": {}}
        fn(state)
        atomic.atomic_write_text(p, json.dumps(state, indent=1))
        return state


# --------------------------------------------------------------------------- subprocess steps


def _tdsg_cmd() -> list[str]:
    """The `tdsg` CLI of this interpreter (works without the console script on PATH)."""
    return [sys.executable, "-m", "tdsg_ros.cli"]


def _child_env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "TDSG_NUM_THREADS"):
        env[k] = str(threads)
    env.setdefault("MUJOCO_GL", "egl")
    return env


def _run_logged(cmd: list[str], log: Path, threads: int) -> None:
    """Run a command with output appended to `log`; raise with the log's tail if it fails."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"\n$ {shlex.join(cmd)}   # {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=_child_env(threads)).returncode
    if rc != 0:
        tail = "".join(log.read_text().splitlines(keepends=True)[-15:])
        raise RuntimeError(f"command failed (exit {rc}): {shlex.join(cmd)}\nlast lines of {log}:\n{tail}")


def bag_path(d: DatasetSpec) -> Path:
    """Where the dataset's bag is recorded before conversion: beside the .npz, `<name>.bag/`."""
    p = Path(d.path)
    return p.with_name(p.stem + ".bag")


def collect_cmds(d: DatasetSpec) -> list[list[str]]:
    """`tdsg collect` into a bag, then `tdsg bag convert` into the dataset file (the user's pipeline)."""
    if not d.collect:
        raise FileNotFoundError(
            f"dataset {d.name}: {d.path} does not exist and the config gives no 'collect' args"
        )
    bag = bag_path(d)
    cmds = []
    if not (bag / "metadata.yaml").exists():
        cmds.append([*_tdsg_cmd(), "collect", *d.collect, "--out", str(bag), "--no-progress"])
    cmds.append([*_tdsg_cmd(), "bag", "convert", str(bag), "--out", d.path, "--env", d.env, "--no-progress"])
    return cmds


def job_overrides(job: Job) -> dict[str, Any]:
    """Dataset-level overrides for the job's method, then the method row's own (which win)."""
    return {**job.dataset.overrides_for(job.method.method), **dict(job.method.overrides)}


def train_cmd(cfg: BenchConfig, job: Job, run_dir: Path) -> list[str]:
    """The training subprocess: `train_job` below, i.e. the trainer `tdsg train` runs, in segments."""
    cmd = [
        sys.executable, "-m", "tdsg_learning.experiments.runner", "train-job",
        "--method", job.method.method,
        "--dataset", job.dataset.path,
        "--env", job.dataset.env,
        "--preset", cfg.preset,
        "--seed", str(job.seed),
        "--out", str(run_dir),
        "--snapshots", str(cfg.eval.evaluations),
        "--snapshot-every", str(cfg.eval.snapshot_every),
        "--threads", str(cfg.threads),
        *cfg.train_args,
    ]  # fmt: skip
    for k, v in sorted(job_overrides(job).items()):
        cmd += ["--set", f"{k}={json.dumps(v)}"]
    return cmd


def eval_job_cmd(cfg: BenchConfig, job: Job, todo: list[dict[str, Any]]) -> list[str]:
    """The evaluation subprocess: `eval_job` below, each item what `tdsg eval` would do."""
    spec = {
        "env": job.dataset.env,
        "suite_episodes": cfg.eval.suite_episodes,
        "random_pairs": cfg.eval.random_pairs,
        "workers": cfg.eval.workers,
        "seed": cfg.eval.seed,
        "items": todo,
    }
    return [sys.executable, "-m", "tdsg_learning.experiments.runner", "eval-job", "--spec", json.dumps(spec)]


def eval_job(spec: dict[str, Any]) -> None:
    """Evaluate each item (a snapshot on a task set) with `evaluate.evaluate`, writing its JSON."""
    import functools

    from tdsg_learning.evaluation import evaluate

    for item in spec["items"]:
        episodes = spec["suite_episodes"] if item["tasks"] == "suite" else spec["random_pairs"]
        rep = evaluate.evaluate(
            item["target"], spec["env"], task_set=item["tasks"], episodes=episodes, workers=spec["workers"],
            seed=spec["seed"], render=item["render"], figure=item["render"], out=item["out"],
            policy_factory=functools.partial(evaluate.load_policy, item["target"], "cpu"),
        )  # fmt: skip
        print(f"{item['target']} {item['tasks']}: success {100 * rep['success']:.1f}% -> {item['out']}")


# --------------------------------------------------------------------------- training in segments, snapshots

SNAPSHOTS = "snapshots"
DONE = "bench_done.json"


def snapshot_points(total: int, count: int, every: int) -> list[int]:
    """Global steps of the snapshots: the final step and `count − 1` more, `every` apart, before it."""
    if total <= 0:
        raise ValueError(f"a run with {total} gradient steps has nothing to snapshot")
    return sorted({total - k * every for k in range(max(1, count)) if total - k * every > 0})


def trained_steps(run_dir: Path, offsets: list[int]) -> int:
    """Global gradient steps a run directory holds (its resume checkpoint; the total when finished)."""
    from tdsg_learning.training import rundir

    if (run_dir / rundir.WEIGHTS).exists():
        return offsets[-1]
    ckpt = run_dir / rundir.CHECKPOINTS / rundir.LATEST
    if not ckpt.exists():
        return 0
    import torch

    c = torch.load(ckpt, map_location="cpu", weights_only=True)
    return int(offsets[int(c["stage"])] + int(c["step"]))


def _export_snapshot(run_dir: Path, snap: Path, agent: Any, config: Any, obs_dim: int, act_dim: int) -> None:
    """A loadable run directory at the current training step: config.json, artifacts, weights."""
    import shutil

    import torch

    from tdsg_learning.training import rundir

    tmp = snap.with_name(f".{snap.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for f in run_dir.iterdir():
        if f.is_file() and (f.name == rundir.CONFIG or f.suffix == ".npz"):
            shutil.copy2(f, tmp / f.name)
    final = run_dir / rundir.WEIGHTS
    if final.exists():
        shutil.copy2(final, tmp / rundir.WEIGHTS)
    else:
        ckpt = torch.load(run_dir / rundir.CHECKPOINTS / rundir.LATEST, map_location="cpu", weights_only=True)
        nets = agent.build_networks(config, obs_dim, act_dim)
        for k, net in nets.items():
            net.load_state_dict(ckpt["nets"][k])
        rundir.save_weights(tmp / rundir.WEIGHTS, nets)
    shutil.rmtree(snap, ignore_errors=True)
    os.replace(tmp, snap)


def train_job(
    method: str,
    dataset_path: str,
    env: str,
    preset: str,
    seed: int,
    out: str | Path,
    overrides: dict[str, Any],
    snapshots: int = 3,
    snapshot_every: int = 0,
    progress: bool = True,
) -> list[tuple[int, Path]]:
    """Train with `trainer.train` (what `tdsg train` runs), pausing at each snapshot step to save a copy.

    Resumable at any point: the trainer resumes from its checkpoint, and a
    finished snapshot is never redone. Returns [(global step, snapshot dir)].
    """
    import shutil

    import numpy as np

    from tdsg_learning.data import dataset as dataset_lib
    from tdsg_learning.data.sampling import GCDataset
    from tdsg_learning.training import presets, rundir, trainer

    run_dir = Path(out)
    agent = trainer.agent_module(method)
    config = agent.config_for(preset, env, **overrides)
    data = dataset_lib.load(dataset_path)
    obs = np.asarray(data.observations, dtype=np.float32)
    act = np.asarray(data.actions, dtype=np.float32)
    # The stage list (hence the step count) is built the way the trainer builds it.
    probe = GCDataset(obs, act, np.asarray(data.terminals), device="cpu", seed=seed)
    nets = agent.build_networks(config, probe.obs_dim, probe.act_dim)
    steps = [s.steps for s in agent.stages(config, probe, nets)]
    del probe, nets
    offsets = [int(x) for x in np.cumsum([0, *steps])]
    sc = presets.scale(preset)
    every = snapshot_every or sc.checkpoint_every
    points = snapshot_points(offsets[-1], snapshots, every)
    if (run_dir / rundir.CONFIG).exists() and trained_steps(run_dir, offsets) == 0:
        # Killed before the first checkpoint: nothing to resume from; keep the remains aside.
        aside = run_dir.with_name(f"{run_dir.name}.incomplete-{int(time.time())}")
        shutil.move(str(run_dir), aside)
        print(f"{run_dir}: no checkpoint to resume from; moved to {aside}", file=sys.stderr)
    done: list[tuple[int, Path]] = []
    for p in points:
        snap = run_dir / SNAPSHOTS / f"step_{p}"
        if (snap / rundir.WEIGHTS).exists():
            done.append((p, snap))
            continue
        cur = trained_steps(run_dir, offsets)
        if cur > p:
            # Passed without a snapshot (an older run); this point cannot be recovered.
            print(f"{run_dir}: already at step {cur}, snapshot at {p} skipped", file=sys.stderr)
            continue
        if cur < p:
            opts = trainer.TrainOptions(
                log_every=sc.log_every, checkpoint_every=sc.checkpoint_every, progress=progress,
                stop_after=None if p == offsets[-1] else p - cur,
            )  # fmt: skip
            resume = (run_dir / rundir.CONFIG).exists()
            trainer.train(run_dir, method, config, data, env, preset, seed=seed, resume=resume, options=opts,
                          dataset_path=str(dataset_path))  # fmt: skip
        if trained_steps(run_dir, offsets) != p:
            raise RuntimeError(f"{run_dir}: expected to be at step {p}, at {trained_steps(run_dir, offsets)}")
        _export_snapshot(run_dir, snap, agent, config, obs.shape[1], act.shape[1])
        done.append((p, snap))
    rundir.write_json(
        run_dir / DONE, {"snapshots": [[p, d.name] for p, d in done], "total_steps": offsets[-1]}
    )
    return done


def snapshots(run_dir: Path) -> list[tuple[int, Path]]:
    """The run's snapshots, oldest first, as recorded when `train_job` finished (names under snapshots/)."""
    rec = json.loads((run_dir / DONE).read_text())
    return [(int(p), run_dir / SNAPSHOTS / Path(name).name) for p, name in rec["snapshots"]]


def train_done(run_dir: Path) -> bool:
    return (run_dir / DONE).exists()


def run_job(cfg: BenchConfig, paths: Paths, job: Job) -> dict[str, Any]:
    """Train (or resume) and evaluate one job; every completed step is skipped on the next call."""
    run_dir = paths.run_dir(job)
    t0 = time.monotonic()
    timing = {"train_s": 0.0, "eval_s": 0.0}
    if not train_done(run_dir):
        ts = time.monotonic()
        _run_logged(train_cmd(cfg, job, run_dir), paths.log(job, "train"), cfg.threads)
        if not train_done(run_dir):
            raise RuntimeError(f"{job.job_id}: training exited 0 but {run_dir / DONE} is missing")
        timing["train_s"] = time.monotonic() - ts
    snaps = snapshots(run_dir)
    evals: dict[str, list[dict[str, Any]]] = {ts: [] for ts in TASK_SETS}
    edir = paths.eval_dir(job)
    from tdsg_learning.envs import tasks

    n_tasks = len(tasks.suite(job.dataset.env))
    todo = []
    for i, (step, target) in enumerate(snaps):
        for task_set in TASK_SETS:
            out = edir / f"step{step}-{task_set}.json"
            if not _eval_current(out, cfg.eval, task_set, n_tasks):
                # Videos and the Figure-4 plot once, for the final snapshot's suite evaluation.
                render = cfg.eval.render and task_set == "suite" and i == len(snaps) - 1
                todo.append({"target": str(target), "tasks": task_set, "out": str(out), "render": render})
    if todo:
        # One process for all of a job's evaluations: interpreter + torch + MuJoCo start once.
        ts = time.monotonic()
        _run_logged(eval_job_cmd(cfg, job, todo), paths.log(job, "eval"), cfg.threads)
        timing["eval_s"] += time.monotonic() - ts
    for step, _ in snaps:
        for task_set in TASK_SETS:
            rep = json.loads((edir / f"step{step}-{task_set}.json").read_text())
            evals[task_set].append({"step": step, "success": float(rep["success"]), "ci95": rep["ci95"]})
    _write_evals_csv(run_dir, evals)
    curve = None
    try:
        from tdsg_learning.viz import plots

        curve = str(
            plots.learning_curves(
                run_dir, paths.root / "curves" / f"{job.job_id.replace('/', '__')}.png", title=job.job_id
            )
        )
    except (FileNotFoundError, ValueError) as e:
        curve = f"not drawn: {e}"
    result = {
        "job": job.job_id,
        "dataset": job.dataset.name,
        "env": job.dataset.env,
        "label": job.method.label,
        "method": job.method.method,
        "seed": job.seed,
        "run_dir": str(run_dir),
        "evaluations": evals,
        # The table's number: the mean of the last `table_last` evaluations.
        "suite": float(np.mean([e["success"] for e in evals["suite"][-cfg.eval.table_last :]])),
        "random": float(np.mean([e["success"] for e in evals["random"][-cfg.eval.table_last :]])),
        "n_evaluations": len(snaps),
        "curve": curve,
        "wall_s_this_session": round(time.monotonic() - t0, 1),
        # Epoch seconds: the table's wall clock and how many jobs really ran side by side.
        "started_at": round(time.time() - (time.monotonic() - t0), 1),
        "finished_at": round(time.time(), 1),
        **{k: round(v, 1) for k, v in timing.items()},
    }

    def record(state: dict) -> None:
        prev = state["jobs"].get(job.job_id, {})
        result["train_s_total"] = round(prev.get("train_s_total", 0.0) + timing["train_s"], 1)
        result["eval_s_total"] = round(prev.get("eval_s_total", 0.0) + timing["eval_s"], 1)
        state["jobs"][job.job_id] = result

    _update_state(paths.root, record)
    return result


def _eval_current(path: Path, ev: EvalSpec, task_set: str, n_tasks: int) -> bool:
    """An evaluation file exists and was made with this config's protocol (else it is redone)."""
    if not path.exists():
        return False
    rep = json.loads(path.read_text())
    episodes = n_tasks * ev.suite_episodes if task_set == "suite" else ev.random_pairs
    return rep.get("episodes") == episodes and rep.get("seed") == ev.seed and rep.get("tasks") == task_set


def _write_evals_csv(run_dir: Path, evals: dict[str, list[dict[str, Any]]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["step", "tasks", "success", "ci95_lo", "ci95_hi"])
    for ts, rows in evals.items():
        for r in rows:
            w.writerow([r["step"], ts, f"{r['success']:.4f}", f"{r['ci95'][0]:.4f}", f"{r['ci95'][1]:.4f}"])
    atomic.atomic_write_text(run_dir / "evals.csv", buf.getvalue())


# --------------------------------------------------------------------------- tables


def _mean_std(xs: list[float]) -> tuple[float, float]:
    if not xs:
        return (math.nan, math.nan)
    a = np.asarray(xs, dtype=float)
    # Sample std over seeds (ddof=1), 0 for a single seed.
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def aggregate(cfg: BenchConfig, results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (dataset, method label): mean ± std over seeds of each seed's last-K mean."""
    rows = []
    for d in cfg.datasets:
        for m in cfg.methods:
            if d.methods and m.label not in d.methods:
                continue
            rs = sorted(
                (r for r in results if r["dataset"] == d.name and r["label"] == m.label),
                key=lambda r: r["seed"],
            )
            su, ss = _mean_std([r["suite"] for r in rs])
            ru, rsd = _mean_std([r["random"] for r in rs])
            rows.append(
                {
                    "dataset": d.name,
                    "env": d.env,
                    "method": m.label,
                    "base_method": m.method,
                    "overrides": json.dumps(dict(m.overrides)) if m.overrides else "",
                    "seeds_done": len(rs),
                    "seeds_planned": len([x for x in m.seeds if not d.seeds or x in d.seeds]),
                    "suite_mean": su,
                    "suite_std": ss,
                    "random_mean": ru,
                    "random_std": rsd,
                    "suite_per_seed": " ".join(f"{100 * r['suite']:.0f}" for r in rs),
                    "random_per_seed": " ".join(f"{100 * r['random']:.0f}" for r in rs),
                }
            )
    return rows


def hardware() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["cuda"] = torch.cuda.is_available()
    except ImportError:
        pass
    try:
        info["load_avg"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


def wall_clock(sessions: list[dict[str, Any]], results: list[dict[str, Any]]) -> tuple[float, int]:
    """(seconds from the first session's start to the last session end or job finish, the most jobs
    that ran at once). Concurrency counts overlapping job intervals where jobs recorded them, and
    falls back to the sessions' own `parallel` for runs from before jobs were timestamped."""
    import calendar

    def epoch(x: dict[str, Any]) -> float:
        return float(calendar.timegm(time.strptime(x["start"], "%Y-%m-%dT%H:%M:%SZ")))

    timed = [x for x in sessions if "start" in x]
    if not timed:
        return 0.0, 1
    starts = [epoch(x) for x in timed]
    ends = [t + x.get("wall_s", 0.0) for t, x in zip(starts, timed, strict=True)]
    ends += [r["finished_at"] for r in results if "finished_at" in r]
    events = sorted(
        [(r["started_at"], 1) for r in results if "started_at" in r]
        + [(r["finished_at"], -1) for r in results if "finished_at" in r],
        key=lambda e: (e[0], e[1]),
    )
    most = running = 0
    for _, delta in events:
        running += delta
        most = max(most, running)
    most = max(most, max((x.get("parallel", 1) for x in sessions), default=1))
    return max(ends) - min(starts), most


# Bins of BFS cell distance for the random set's breakdown: [6, 10), [10, 15), [15, ∞). A stitch
# trajectory spans 4 cells, so the farther bins are the pairs that need trajectories joined.
DISTANCE_BINS: tuple[int, ...] = (6, 10, 15)


def _bin_label(i: int) -> str:
    lo = DISTANCE_BINS[i]
    return f"{lo}-{DISTANCE_BINS[i + 1] - 1}" if i + 1 < len(DISTANCE_BINS) else f"≥{lo}"


def _pooled_tasks(
    cfg: BenchConfig, paths: Paths, results: list[dict[str, Any]], task_set: str, bucket_of
) -> list[dict[str, Any]]:
    """Episodes and successes per bucket for each (dataset, method label), pooled over the seeds and
    the last `table_last` evaluations of `task_set`. `bucket_of(dataset, task_id, entry)` maps one task entry
    of an evaluation report to a bucket index, or None to leave it out."""
    rows = []
    for d in cfg.datasets:
        for m in cfg.methods:
            wins: dict[int, int] = {}
            counts: dict[int, int] = {}
            for r in (r for r in results if r["dataset"] == d.name and r["label"] == m.label):
                edir = paths.eval_dir(Job(d, m, r["seed"]))
                for e in r.get("evaluations", {}).get(task_set, [])[-cfg.eval.table_last :]:
                    rep = json.loads((edir / f"step{e['step']}-{task_set}.json").read_text())
                    for task_id, t in rep["per_task"].items():
                        b = bucket_of(d, task_id, t)
                        if b is not None:
                            wins[b] = wins.get(b, 0) + int(t["successes"])
                            counts[b] = counts.get(b, 0) + int(t["episodes"])
            if counts:
                rows.append({"dataset": d.name, "method": m.label, "wins": wins, "episodes": counts})
    return rows


def success_by_distance(
    cfg: BenchConfig, paths: Paths, results: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """Random-set success per BFS-distance bin (index into DISTANCE_BINS) for each (dataset, method)."""
    from tdsg_learning.envs import parse_name
    from tdsg_learning.envs.maze import geometry

    mazes = {d.env: geometry(parse_name(d.env)[1]) for d in cfg.datasets}
    dist_to: dict[tuple[str, tuple[int, int]], np.ndarray] = {}  # BFS distances per (env, goal cell)

    def bin_of(d: DatasetSpec, task_id: str, t: dict[str, Any]) -> int | None:
        key = (d.env, tuple(t["goal_cell"]))
        if key not in dist_to:
            dist_to[key] = mazes[d.env].bfs_distances(key[1])
        b = int(np.searchsorted(DISTANCE_BINS, dist_to[key][tuple(t["start_cell"])], side="right")) - 1
        return b if b >= 0 else None  # None: closer than the random set's 6-cell minimum

    return _pooled_tasks(cfg, paths, results, "random", bin_of)


def success_by_suite_task(
    cfg: BenchConfig, paths: Paths, results: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """Suite success per task id (1..5) for each (dataset, method)."""
    return _pooled_tasks(cfg, paths, results, "suite", lambda d, task_id, t: int(task_id))


def _pooled_table(rows: list[dict[str, Any]], buckets: list[int], headers: list[str]) -> list[str]:
    lines = ["| dataset | method | " + " | ".join(headers) + " |", "|---|---|" + "---|" * len(headers)]
    for r in rows:
        cells = []
        for b in buckets:
            n = r["episodes"].get(b, 0)
            cells.append(f"{100 * r['wins'].get(b, 0) / n:.0f} ({n})" if n else "—")
        lines.append(f"| {r['dataset']} | {r['method']} | " + " | ".join(cells) + " |")
    return lines


def _pct(mean: float, std: float) -> str:
    if math.isnan(mean):
        return "—"
    return f"{100 * mean:.1f} ± {100 * std:.1f}"


def write_tables(cfg: BenchConfig, paths: Paths, command: str) -> dict[str, Path]:
    """table.md, table.csv, runs.csv and table.png from the finished jobs in state.json."""
    state_p = paths.root / "state.json"
    state = json.loads(state_p.read_text()) if state_p.exists() else {"sessions": [], "jobs": {}}
    wanted = {j.job_id for j in jobs_of(cfg)}
    results = [r for jid, r in state["jobs"].items() if jid in wanted]
    rows = aggregate(cfg, results)
    out: dict[str, Path] = {}
    buf = io.StringIO()
    fields = list(rows[0].keys()) if rows else ["dataset", "method"]
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in r.items()})
    out["csv"] = paths.root / "table.csv"
    atomic.atomic_write_text(out["csv"], buf.getvalue())
    buf = io.StringIO()
    rfields = [
        "dataset",
        "method",
        "label",
        "seed",
        "suite",
        "random",
        "n_evaluations",
        "train_s_total",
        "eval_s_total",
    ]
    w = csv.DictWriter(buf, fieldnames=rfields, extrasaction="ignore")
    w.writeheader()
    for r in sorted(results, key=lambda r: r["job"]):
        w.writerow(r)
    out["runs"] = paths.root / "runs.csv"
    atomic.atomic_write_text(out["runs"], buf.getvalue())

    sessions = state.get("sessions", [])
    elapsed, side_by_side = wall_clock(sessions, results)
    job_s = sum(r.get("train_s_total", 0.0) + r.get("eval_s_total", 0.0) for r in results)
    hw = sessions[-1].get("hardware", hardware()) if sessions else hardware()
    ev = cfg.eval
    lines = [
        f"# {cfg.name}",
        "",
        *([cfg.description, ""] if cfg.description else []),
        f"- command: `{command}`",
        f"- config: `{cfg.source}`; preset `{cfg.preset}`; {len(wanted)} jobs, {len(results)} finished",
        f"- protocol: success = mean of each run's last {ev.table_last} of {ev.evaluations} snapshot "
        f"evaluations ({ev.snapshot_every or 'checkpoint_every'} steps apart); "
        f"suite = the env's 5 tasks × {ev.suite_episodes} episodes; random = {ev.random_pairs} held-out "
        f"(start, goal) pairs ≥ 6 BFS cells apart, 1 episode each (seed {ev.seed}); "
        "table = mean ± std over seeds (%)",
        f"- hardware: {hw.get('cpu', '?')}, {hw.get('cores', '?')} cores, torch {hw.get('torch', '?')}, "
        f"cuda {hw.get('cuda', '?')}; {cfg.threads} thread(s) per job, "
        f"up to {side_by_side} jobs side by side; "
        f"load average at the last session start {hw.get('load_avg', '?')}",
        f"- wall clock: {elapsed / 3600:.2f} h from the first session's start to the last finish, over "
        f"{len(sessions)} session(s); {job_s / 3600:.2f} h of job time (train + eval, summed over jobs)",
        "",
        "| dataset | method | seeds | suite success (%) | random success (%) "
        "| suite per seed | random per seed |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['dataset']} | {r['method']} | {r['seeds_done']}/{r['seeds_planned']} | "
            f"{_pct(r['suite_mean'], r['suite_std'])} | {_pct(r['random_mean'], r['random_std'])} | "
            f"{r['suite_per_seed']} | {r['random_per_seed']} |"
        )
    by_dist = success_by_distance(cfg, paths, results)
    if by_dist:
        lines += [
            "",
            "Random-set success by BFS cell distance of the pair, pooled over seeds and the last "
            f"{ev.table_last} evaluations: % (episodes)",
            "",
            *_pooled_table(
                by_dist,
                list(range(len(DISTANCE_BINS))),
                [f"{_bin_label(i)} cells" for i in range(len(DISTANCE_BINS))],
            ),
        ]
    by_task = success_by_suite_task(cfg, paths, results)
    if by_task:
        ids = sorted({b for r in by_task for b in r["episodes"]})
        lines += [
            "",
            f"Suite success per task, pooled over seeds and the last {ev.table_last} evaluations: "
            "% (episodes)",
            "",
            *_pooled_table(by_task, ids, [f"task {i}" for i in ids]),
        ]
    failed = state.get("failed", {})
    failed = {k: v for k, v in failed.items() if k in wanted and k not in state["jobs"]}
    if failed:
        lines += ["", "Failed jobs (last error):", ""]
        lines += [f"- `{k}`: {v.splitlines()[0] if v else ''}" for k, v in sorted(failed.items())]
    out["md"] = paths.root / "table.md"
    atomic.atomic_write_text(out["md"], "\n".join(lines) + "\n")
    done_rows = [r for r in rows if r["seeds_done"]]
    if done_rows:
        from tdsg_learning.viz import plots

        out["png"] = plots.bar_chart(done_rows, paths.root / "table.png", title=cfg.name)
    return out


# --------------------------------------------------------------------------- the runner


def _ensure_dataset(d: DatasetSpec, paths: Paths, threads: int) -> None:
    if Path(d.path).exists():
        return
    Path(d.path).parent.mkdir(parents=True, exist_ok=True)
    log = paths.log(None, f"collect__{d.name}")
    for cmd in collect_cmds(d):
        _run_logged(cmd, log, threads)
    if not Path(d.path).exists():
        raise RuntimeError(f"collection exited 0 but {d.path} is missing (see {log})")


def plan(cfg: BenchConfig) -> list[str]:
    """Human-readable list of what `run` would do now (skips finished steps)."""
    paths = paths_of(cfg)
    lines = []
    for d in cfg.datasets:
        if not Path(d.path).exists():
            lines += [f"collect {d.name}: {shlex.join(c)}" for c in collect_cmds(d)]
    for j in jobs_of(cfg):
        rd = paths.run_dir(j)
        status = "trained" if train_done(rd) else "train"
        lines.append(f"{j.job_id}: {status} -> {rd}")
    return lines


def run(
    cfg: BenchConfig, command: str = "", only: str | None = None, show_progress: bool = True
) -> dict[str, Any]:
    """Run every unfinished job of `cfg` (resuming), then write the tables. Returns a summary."""
    from tqdm import tqdm

    paths = paths_of(cfg)
    paths.root.mkdir(parents=True, exist_ok=True)
    jobs = [j for j in jobs_of(cfg) if only is None or only in j.job_id]
    if not jobs:
        raise ValueError(f"{cfg.source}: no jobs" + (f" match --only {only!r}" if only else ""))
    n_par = parallel_jobs(cfg, len(jobs))
    started = time.time()
    session = {
        "id": f"{started:.3f}-{os.getpid()}",
        "start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "parallel": n_par,
        "hardware": hardware(),
        "command": command,
    }
    _update_state(paths.root, lambda s: s["sessions"].append({**session, "wall_s": 0.0}))

    def close_session(state: dict) -> None:
        # This run's own entry: another `tdsg bench` of the same config may have appended since.
        mine = [x for x in state["sessions"] if x.get("id") == session["id"]]
        for x in mine or state["sessions"][-1:]:
            x["wall_s"] = round(time.time() - started, 1)

    errors: dict[str, str] = {}
    try:
        needed = {j.dataset.name: j.dataset for j in jobs}
        with cf.ThreadPoolExecutor(max_workers=n_par) as ex:
            futs = {ex.submit(_ensure_dataset, d, paths, cfg.threads): name for name, d in needed.items()}
            for f in cf.as_completed(futs):
                try:
                    f.result()
                except Exception as e:  # noqa: BLE001 - reported per dataset, the others go on
                    errors[f"collect {futs[f]}"] = str(e)
        jobs = [j for j in jobs if f"collect {j.dataset.name}" not in errors]
        bar = tqdm(total=len(jobs), desc=f"bench {cfg.name}", unit="job", disable=not show_progress)
        with cf.ThreadPoolExecutor(max_workers=n_par) as ex:
            futs = {ex.submit(run_job, cfg, paths, j): j for j in jobs}
            for f in cf.as_completed(futs):
                j = futs[f]
                try:
                    r = f.result()
                    bar.set_postfix_str(
                        f"{j.job_id}: suite {100 * r['suite']:.0f}% random {100 * r['random']:.0f}%"
                    )
                except Exception as e:  # noqa: BLE001 - one failed job must not stop the bench
                    errors[j.job_id] = str(e)
                    bar.write(f"FAILED {j.job_id}: {str(e).splitlines()[0]}")
                bar.update(1)
                _update_state(paths.root, close_session)  # a killed run still leaves its wall clock
        bar.close()
    finally:

        def finish(state: dict) -> None:
            close_session(state)
            fails = state.setdefault("failed", {})
            for k, v in errors.items():
                fails[k] = v
            for j in jobs:
                if j.job_id not in errors:
                    fails.pop(j.job_id, None)

        _update_state(paths.root, finish)
        tables = write_tables(cfg, paths, command)
    return {
        "root": str(paths.root),
        "tables": {k: str(v) for k, v in tables.items()},
        "errors": errors,
        "jobs": len(jobs),
    }


def main(argv: list[str] | None = None) -> int:
    """`python -m tdsg_learning.experiments.runner train-job ...`: the bench's training subprocess."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m tdsg_learning.experiments.runner")
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train-job", help="train one bench job in segments, saving snapshots")
    t.add_argument("--method", required=True)
    t.add_argument("--dataset", required=True)
    t.add_argument("--env", required=True)
    t.add_argument("--preset", required=True)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", required=True)
    t.add_argument("--snapshots", type=int, default=3)
    t.add_argument("--snapshot-every", type=int, default=0)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=JSON")
    t.add_argument("--no-progress", action="store_true")
    e = sub.add_parser("eval-job", help="evaluate snapshots of one bench job")
    e.add_argument(
        "--spec", required=True, help="JSON: env, suite_episodes, random_pairs, workers, seed, items"
    )
    e.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    if args.cmd == "eval-job":
        eval_job(json.loads(args.spec))
        return 0
    overrides = {}
    for item in args.overrides:
        if "=" not in item:
            p.error(f"--set expects KEY=JSON, got {item!r}")
        k, v = item.split("=", 1)
        try:
            overrides[k] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k] = v
    done = train_job(args.method, args.dataset, args.env, args.preset, args.seed, args.out, overrides,
                     args.snapshots, args.snapshot_every, progress=not args.no_progress)  # fmt: skip
    print(f"trained {args.out}: snapshots at steps {[s for s, _ in done]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
