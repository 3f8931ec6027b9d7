"""`tdsg bench CONFIG`: datasets × methods × seeds, trained and evaluated, summarised in a table.

A bench config (YAML, see configs/bench/) names the datasets (collected with `tdsg collect` when
the file is missing), the methods (each row a method plus config overrides and its seeds), the
preset, the compute every job gets (a time budget, or calibrated step counts: `rates`) and the
evaluation protocol. Every step of every job leaves a file behind when it completes, so a stopped
run resumes where it stopped: a collected dataset, a trained run (`tdsg train` resumes from its own
checkpoints), one JSON per checkpoint evaluation. The runner itself only orchestrates subprocesses
(the dataset commands its caller gives, then `python -m tdsg_learning.experiments.job` for training
and evaluation): each job gets its own process and thread budget, and a crash in one job leaves
the others running. Modules: `config` (the YAML schema), `state` (paths, state.json), `job` (one
job's training/evaluation), `rates` (step budgets), `tables` and `pooled` (the summaries), this file.

Independent jobs run side by side: with `parallel: auto` the runner starts one single-threaded job
per CPU core (on 2 cores, two 1-thread trainings finish sooner than two 2-thread trainings one
after the other, because small-batch MLP updates do not scale to 2 threads).

Outputs under `results/<name>/`: `table.md`, `table.csv` (mean ± std over seeds of each run's mean
over its last K evaluations, on the suite and on the random pairs), `runs.csv` (one row per seed),
`table.png` (bar chart), `curves/*.png` (learning curves), `logs/` (one log per subprocess),
`state.json` (sessions and wall-clock time used). Long module: one orchestration, top to bottom.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import io
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tdsg_learning.agents import agent_module
from tdsg_learning.experiments import protocol, rates
from tdsg_learning.experiments.config import (
    BACKENDS,
    BenchConfig,
    DatasetSpec,
    EvalSpec,
    Job,
    job_overrides,
    jobs_of,
    parallel_jobs,
)
from tdsg_learning.experiments.job import DONE, finished_snapshots, train_done
from tdsg_learning.experiments.state import Paths, Session, paths_of, update_state
from tdsg_learning.experiments.tables import write_tables
from tdsg_learning.util import atomic, process


def _child_env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "TDSG_NUM_THREADS"):
        env[k] = str(threads)
    env.setdefault("MUJOCO_GL", "egl")
    return process.child_env(env)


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


# How a missing dataset file is made: the commands for one DatasetSpec, run in order. The learning
# library cannot record bags itself (that is tdsg_ros's job), so the caller supplies them
# (`tdsg bench` passes `tdsg collect` + `tdsg bag convert`).
DatasetCommands = Callable[[DatasetSpec], list[list[str]]]


def train_cmd(cfg: BenchConfig, job: Job, run_dir: Path) -> list[str]:
    """The training subprocess: `job.train_job`, i.e. the trainer `tdsg train` runs, with snapshots."""
    cmd = [
        *process.python_module("tdsg_learning.experiments.job"), "train-job",
        "--method", job.method.method,
        "--dataset", job.dataset.path,
        "--env", job.dataset.env,
        "--preset", cfg.preset,
        "--seed", str(job.seed),
        "--out", str(run_dir),
        "--snapshots", str(cfg.eval.evaluations),
        "--snapshot-every", str(snapshot_every(cfg, job)),
        "--threads", str(cfg.threads),
        *cfg.train_args,
    ]  # fmt: skip
    overrides = job_overrides(job)
    minutes = job.method.minutes if job.method.minutes is not None else cfg.minutes
    if cfg.compute is not None:  # fixed step counts from the rates: the same work on any machine
        overrides, cmd = {**overrides, **rates.job_steps(cfg, job)["fields"]}, [*cmd, "--no-time-budget"]
    elif minutes is not None:
        cmd += ["--minutes", str(minutes), "--clock", cfg.clock]
    for k, v in sorted(overrides.items()):
        cmd += ["--set", f"{k}={json.dumps(v)}"]
    return cmd


def snapshot_every(cfg: BenchConfig, job: Job) -> int:
    """eval.snapshot_every, or under eval.snapshot_span the spacing that spreads the evaluations over
    that last fraction of the job's last gradient stage (calibrated budgets fix its length)."""
    if not cfg.eval.snapshot_span:
        return cfg.eval.snapshot_every
    if cfg.compute is None:
        raise ValueError(f"{cfg.source}: eval.snapshot_span needs compute: (fixed step counts per stage)")
    last = list(rates.job_steps(cfg, job)["steps"].values())[-1]
    return protocol.snapshot_every(cfg.eval.snapshot_span, cfg.eval.evaluations, last)


def eval_job_cmd(cfg: BenchConfig, job: Job, todo: list[dict[str, Any]]) -> list[str]:
    """The evaluation subprocess: `job.eval_job`, each item what `tdsg eval` would do."""
    spec = {
        "env": job.dataset.env,
        "suite_episodes": cfg.eval.suite_episodes,
        "random_pairs": cfg.eval.random_pairs,
        "far_pairs": cfg.eval.far_pairs,
        "workers": cfg.eval.workers,
        "seed": cfg.eval.seed,
        "items": todo,
    }
    return [*process.python_module("tdsg_learning.experiments.job"), "eval-job", "--spec", json.dumps(spec)]


def run_job(cfg: BenchConfig, paths: Paths, job: Job) -> dict[str, Any]:
    """Train (or resume) and evaluate one job; every completed step is skipped on the next call."""
    run_dir = paths.run_dir(job)
    t0 = time.monotonic()
    timing = {"train_s": _train(cfg, paths, job, run_dir), "eval_s": 0.0}
    snaps = finished_snapshots(run_dir)
    sets = task_sets_of(cfg, job.dataset.env)
    timing["eval_s"] += _evaluate(cfg, paths, job, snaps, sets)
    evals = _read_evals(paths.eval_dir(job), snaps, sets)
    _write_evals_csv(run_dir, evals)
    value_metric = getattr(agent_module(job.method.method), "VALUE_METRIC", "")
    result = {
        "job": job.job_id,
        "dataset": job.dataset.name,
        "env": job.dataset.env,
        "label": job.method.label,
        "method": job.method.method,
        "seed": job.seed,
        "run_dir": str(run_dir),
        "evaluations": evals,
        # The table's numbers: the mean of the last `table_last` evaluations of each task set.
        **{ts: float(np.mean([e["success"] for e in evals[ts][-cfg.eval.table_last :]])) for ts in sets},
        "n_evaluations": len(snaps),
        "stage_steps": rates.stage_steps_of(run_dir),  # the steps every gradient stage really got
        "value_trend": protocol.value_trend(run_dir, value_metric),
        **({"compute": rates.job_steps(cfg, job)} if cfg.compute is not None else {}),
        "curve": _curve(paths, job, run_dir),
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

    update_state(paths.root, record)
    return result


def _train(cfg: BenchConfig, paths: Paths, job: Job, run_dir: Path) -> float:
    """Train (or resume) the job's run unless it is done; the seconds it took this session."""
    if train_done(run_dir):
        return 0.0
    ts = time.monotonic()
    _run_logged(train_cmd(cfg, job, run_dir), paths.log(job, "train"), cfg.threads)
    if not train_done(run_dir):
        raise RuntimeError(f"{job.job_id}: training exited 0 but {run_dir / DONE} is missing")
    return time.monotonic() - ts


def _evaluate(
    cfg: BenchConfig, paths: Paths, job: Job, snaps: list[tuple[int, Path]], sets: list[str]
) -> float:
    """Evaluate every snapshot on every task set whose report is missing or from another protocol;
    the seconds it took (0 when nothing was left)."""
    from tdsg_learning.envs import tasks

    edir = paths.eval_dir(job)
    n_tasks = len(tasks.suite(job.dataset.env))
    todo = []
    for i, (step, target) in enumerate(snaps):
        for task_set in sets:
            out = edir / f"step{step}-{task_set}.json"
            if not _eval_current(out, cfg.eval, task_set, n_tasks):
                # Videos and the Figure-4 plot once, for the final snapshot's suite evaluation.
                render = cfg.eval.render and task_set == "suite" and i == len(snaps) - 1
                todo.append({"target": str(target), "tasks": task_set, "out": str(out), "render": render})
    if not todo:
        return 0.0
    # One process for all of a job's evaluations: interpreter + torch + MuJoCo start once.
    ts = time.monotonic()
    _run_logged(eval_job_cmd(cfg, job, todo), paths.log(job, "eval"), cfg.threads)
    return time.monotonic() - ts


def _read_evals(
    edir: Path, snaps: list[tuple[int, Path]], sets: list[str]
) -> dict[str, list[dict[str, Any]]]:
    """Per task set, each snapshot's step, success, ci95 and counts from its evaluation report."""
    evals: dict[str, list[dict[str, Any]]] = {ts: [] for ts in sets}
    for step, _ in snaps:
        for task_set in sets:
            rep = json.loads((edir / f"step{step}-{task_set}.json").read_text())
            keep = {"success": float(rep["success"]), "ci95": rep["ci95"]}
            keep |= {"successes": int(rep["successes"]), "episodes": int(rep["episodes"])}
            evals[task_set].append({"step": step, **keep})
    return evals


def _curve(paths: Paths, job: Job, run_dir: Path) -> str:
    """The job's learning-curve PNG, or why it was not drawn."""
    try:
        from tdsg_learning.viz import plots

        return str(
            plots.learning_curves(
                run_dir, paths.root / "curves" / f"{job.job_id.replace('/', '__')}.png", title=job.job_id
            )
        )
    except (FileNotFoundError, ValueError) as e:
        return f"not drawn: {e}"


def _eval_current(path: Path, ev: EvalSpec, task_set: str, n_tasks: int) -> bool:
    """An evaluation file exists and was made with this config's protocol (else it is redone)."""
    if not path.exists():
        return False
    rep = json.loads(path.read_text())
    episodes = n_tasks * ev.suite_episodes if task_set == "suite" else pairs_of(ev, task_set)
    return rep.get("episodes") == episodes and rep.get("seed") == ev.seed and rep.get("tasks") == task_set


def recorded_done(cfg: BenchConfig, paths: Paths, job: Job, state: dict[str, Any]) -> bool:
    """A job state.json records as finished whose run directory is gone (a fresh checkout of
    committed results), with every evaluation it lists still on disk under this protocol: its table
    numbers stand, so it is not trained again. A job whose run directory exists resumes as usual."""
    rec = state.get("jobs", {}).get(job.job_id)
    if not rec or paths.run_dir(job).exists():
        return False
    from tdsg_learning.envs import tasks

    n_tasks = len(tasks.suite(job.dataset.env))
    edir = paths.eval_dir(job)
    sets = task_sets_of(cfg, job.dataset.env)
    evals = rec.get("evaluations", {})
    return all(
        len(evals.get(ts, [])) >= cfg.eval.evaluations
        and all(_eval_current(edir / f"step{e['step']}-{ts}.json", cfg.eval, ts, n_tasks) for e in evals[ts])
        for ts in sets
    )


def pairs_of(ev: EvalSpec, task_set: str) -> int:
    """Episodes of a random-pair task set (one per pair)."""
    return ev.far_pairs if task_set == "far" else ev.random_pairs


def task_sets_of(cfg: BenchConfig, env: str) -> list[str]:
    """The task sets a job on `env` is evaluated on: the far set only where asked and possible."""
    from tdsg_learning.envs import tasks

    return [ts for ts in tasks.task_sets_of(env) if ts != "far" or cfg.eval.far_pairs > 0]


def _write_evals_csv(run_dir: Path, evals: dict[str, list[dict[str, Any]]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["step", "tasks", "success", "ci95_lo", "ci95_hi"])
    for ts, rows in evals.items():
        for r in rows:
            w.writerow([r["step"], ts, f"{r['success']:.4f}", f"{r['ci95'][0]:.4f}", f"{r['ci95'][1]:.4f}"])
    atomic.atomic_write_text(run_dir / "evals.csv", buf.getvalue())


def _ensure_dataset(d: DatasetSpec, paths: Paths, threads: int, dataset_cmds: DatasetCommands) -> None:
    if Path(d.path).exists():
        return
    Path(d.path).parent.mkdir(parents=True, exist_ok=True)
    log = paths.log(None, f"collect__{d.name}")
    for cmd in dataset_cmds(d):
        _run_logged(cmd, log, threads)
    if not Path(d.path).exists():
        raise RuntimeError(f"collection exited 0 but {d.path} is missing (see {log})")


def select_jobs(cfg: BenchConfig, only: str | None = None) -> list[Job]:
    """The jobs of `cfg` whose id contains any of the comma-separated `only` substrings (all: None),
    in the order `only` names them, so the jobs a session can afford run first."""
    wanted = [w for w in (only or "").split(",") if w]
    jobs = [j for w in wanted for j in jobs_of(cfg) if w in j.job_id] if wanted else jobs_of(cfg)
    first: dict[str, Job] = {}
    for j in jobs:
        first.setdefault(j.job_id, j)
    if not first:
        raise ValueError(f"{cfg.source}: no jobs" + (f" match --only {only!r}" if only else ""))
    return list(first.values())


def plan(cfg: BenchConfig, dataset_cmds: DatasetCommands, only: str | None = None) -> list[str]:
    """Human-readable list of what `run` would do now (skips finished steps)."""
    paths = paths_of(cfg)
    jobs, lines = select_jobs(cfg, only), []
    needed = {j.dataset.name for j in jobs}  # what `run` collects: only the selected jobs' datasets
    for d in cfg.datasets:
        if d.name in needed and not Path(d.path).exists():
            lines += [f"collect {d.name}: {shlex.join(c)}" for c in dataset_cmds(d)]
    for j in jobs:
        rd = paths.run_dir(j)
        status = "trained" if train_done(rd) else "train"
        line = f"{j.job_id}: {status} -> {rd}"
        if cfg.compute is not None:  # the work each job gets: fixed steps, whatever the machine
            info = rates.job_steps(cfg, j)
            steps = ", ".join(f"{s} {n}" for s, n in info["steps"].items())
            line += f" (steps: {steps}; = {info['equivalent_minutes']:g} min at {cfg.compute.rates})"
        lines.append(line)
    return lines


def run(
    cfg: BenchConfig,
    dataset_cmds: DatasetCommands,
    command: str = "",
    only: str | None = None,
    show_progress: bool = True,
    backend: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Run every unfinished job of `cfg` (resuming), then write the tables. Returns a summary.

    `backend`: "local" (subprocesses of this process, `parallel` at a time) or "ray" (each job a
    Ray task; `address` None starts Ray on this machine, "auto"/"HOST:PORT" joins a cluster)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "ray":
        from tdsg_learning.experiments import ray_backend

        ray_backend.require_ray()  # before any session is recorded
    paths = paths_of(cfg)
    paths.root.mkdir(parents=True, exist_ok=True)
    jobs = _not_recorded(cfg, paths, select_jobs(cfg, only))
    n_par = parallel_jobs(cfg, len(jobs))
    session = Session.open(paths, n_par, backend, address, command)
    errors: dict[str, str] = {}  # job id or "collect <dataset>": its error, kept in state.json
    try:
        _collect(paths, cfg.threads, jobs, n_par, dataset_cmds, errors)
        jobs = [j for j in jobs if f"collect {j.dataset.name}" not in errors]
        _run_jobs(cfg, paths, jobs, n_par, backend, address, show_progress, session, errors)
    finally:
        # `jobs` as it stands when the run stops: the failures of jobs that ran replace earlier ones.
        update_state(paths.root, lambda state: _finish(state, session, jobs, errors))
        tables = write_tables(cfg, paths, command)
    return {
        "root": str(paths.root),
        "tables": {k: str(v) for k, v in tables.items()},
        "errors": errors,
        "jobs": len(jobs),
    }


def _not_recorded(cfg: BenchConfig, paths: Paths, jobs: list[Job]) -> list[Job]:
    """The jobs left after those state.json records as finished (see recorded_done), said on stderr."""
    kept = update_state(paths.root, lambda s: None)
    recorded = [j for j in jobs if recorded_done(cfg, paths, j, kept)]
    if recorded:
        note = "finished in an earlier session (state.json + evals/): kept as they are"
        print(f"{len(recorded)} job(s) {note}", file=sys.stderr)
    return [j for j in jobs if j not in recorded]


def _collect(
    paths: Paths,
    threads: int,
    jobs: list[Job],
    n_par: int,
    dataset_cmds: DatasetCommands,
    errors: dict[str, str],
) -> None:
    """Collect the jobs' missing datasets, `n_par` at a time; a failure goes to errors["collect <name>"]."""
    needed = {j.dataset.name: j.dataset for j in jobs}
    with cf.ThreadPoolExecutor(max_workers=n_par) as ex:
        futs = {
            ex.submit(_ensure_dataset, d, paths, threads, dataset_cmds): name for name, d in needed.items()
        }
        for f in cf.as_completed(futs):
            try:
                f.result()
            except Exception as e:  # noqa: BLE001 - reported per dataset, the others go on
                errors[f"collect {futs[f]}"] = str(e)


def _run_jobs(
    cfg: BenchConfig,
    paths: Paths,
    jobs: list[Job],
    n_par: int,
    backend: str,
    address: str | None,
    show_progress: bool,
    session: Session,
    errors: dict[str, str],
) -> None:
    """run_job for every job on the backend, with a progress bar; a failure goes to errors[job id]."""
    from tdsg_learning.util import progress

    bar = progress.bar(total=len(jobs), desc=f"bench {cfg.name}", unit="job", enabled=show_progress)

    def on_done(j: Job, r: dict[str, Any] | None, error: str | None) -> None:
        if r is not None:
            bar.set_postfix_str(f"{j.job_id}: suite {100 * r['suite']:.0f}% random {100 * r['random']:.0f}%")
        else:  # one failed job must not stop the bench
            errors[j.job_id] = error or "failed"
            bar.write(f"FAILED {j.job_id}: {errors[j.job_id].splitlines()[0]}")
        bar.update(1)
        update_state(paths.root, session.close)  # a killed run still leaves its wall clock

    if backend == "ray":
        from tdsg_learning.experiments import ray_backend

        ray_backend.run_jobs(run_job, cfg, paths, jobs, on_done, address, n_par)
    else:
        with cf.ThreadPoolExecutor(max_workers=n_par) as ex:
            futs = {ex.submit(run_job, cfg, paths, j): j for j in jobs}
            for f in cf.as_completed(futs):
                try:
                    on_done(futs[f], f.result(), None)
                except Exception as e:  # noqa: BLE001 - reported as the job's failure
                    on_done(futs[f], None, str(e))
    bar.close()


def _finish(state: dict, session: Session, jobs: list[Job], errors: dict[str, str]) -> None:
    """Close the session and record this run's failures; a job that ran and succeeded loses its old one."""
    session.close(state)
    fails = state.setdefault("failed", {})
    for k, v in errors.items():
        fails[k] = v
    for j in jobs:
        if j.job_id not in errors:
            fails.pop(j.job_id, None)
