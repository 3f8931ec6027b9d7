"""TDSG against HIQL and GCBC on the ant at equal work: each snapshot's work in calibrated CPU-minutes,
its suite (5 × 20) and 200 random pairs, and the mean of each job's last snapshots (issue 28).

    .venv/bin/python benchmarks/antmaze_equal_compute.py \\
        --job tdsg=runs/med-tdsg@125000,135000,145000 \\
        --job hiql=runs/med-hiql@70362,78180,83126 \\
        --out docs/results/antmaze-equal-compute

A job is LABEL=RUN_DIR@STEP,STEP,... : a run trained with snapshots (`experiments.job train-job`) and
the global steps of the snapshots to evaluate. The method, env and stage steps come from the run's
config.json; a snapshot's work is `rates.equivalent_minutes` of the stage steps it had done (earlier
stages complete, the last one up to the snapshot), so runs of different methods line up by work, not
by wall clock. TDSG runs with a torso-frame low level are evaluated with ego_pool="window" (the
default of runs recorded since it exists; older runs lack the field and would get "anchors").

Every evaluation is `tdsg eval` on the snapshot, written as JSON under --out and kept: running the
command again evaluates only what is missing. --reuse DIR also accepts an evaluation already written
elsewhere when its recorded run, task set, episodes, seed and deployment settings are the same.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TASKS = (("suite", 20), ("random", 200))  # (task set, episodes per task / pairs)
DISTANCE_BINS = ((6, 7), (8, 9), (10, 11), (12, 14), (15, 99))  # BFS cells start-goal (random: >= 6)


@dataclass(frozen=True)
class Snapshot:
    label: str
    method: str
    env: str
    step: int
    path: Path
    minutes: float  # calibrated CPU-minutes of work done at this snapshot
    deploy: dict


def stage_steps_at(method: str, config: Any, global_step: int) -> dict[str, int]:
    """{stage: steps done} at a snapshot taken at `global_step` (stages run one after another)."""
    from tdsg_learning.agents import agent_module
    from tdsg_learning.experiments import rates

    agent = agent_module(method)
    left, done = global_step, {}
    for stage in rates.gradient_stages(agent, config):
        n = min(left, int(getattr(config, agent.STEP_FIELDS[stage])))
        done[stage], left = n, left - n
    if left:
        raise ValueError(f"snapshot step {global_step} is past the run's {sum(done.values())} steps")
    return done


def eval_file(out: Path, label: str, step: int, tasks: str, seed: int) -> Path:
    """Where a snapshot's evaluation on a task set is kept (one label per job)."""
    return out / f"{label}-s{step}-{tasks}-seed{seed}.json"


def recorded_snapshots(label: str, run: Path, steps: list[int], out: Path, seed: int) -> list[Snapshot]:
    """A job whose run directory is gone from this machine (runs stay out of git): its snapshots'
    env, method and work as `table.json` under `out` recorded them, and its deployment settings
    from the evaluation files there, which must name this run."""
    table = out / "table.json"
    rows = json.loads(table.read_text()) if table.exists() else []
    snaps = []
    for step in steps:
        row = next((r for r in rows if r["job"] == label and r["step"] == step), None)
        evals = [f for t, _ in TASKS if (f := eval_file(out, label, step, t, seed)).exists()]
        if row is None or not evals:
            raise SystemExit(f"--job {label}: no run {run} and no record of step {step} in {table}")
        rec = json.loads(evals[0].read_text())
        path = run / "snapshots" / f"step_{step}"
        if Path(rec["run"]).resolve() != path:
            raise SystemExit(f"--job {label}: {evals[0]} evaluated {rec['run']}, not {path}")
        snaps.append(Snapshot(label, row["method"], row["env"], step, path, row["minutes"], rec["deploy"]))
    print(f"{label}: {run} is not on this machine; using its recorded snapshots in {out}")
    return snaps


def snapshots_of(spec: str, rates_file: Path, out: Path, seed: int) -> list[Snapshot]:
    from tdsg_learning import agents
    from tdsg_learning.experiments import rates

    label, _, rest = spec.partition("=")
    run_s, _, steps_s = rest.rpartition("@")
    if not label or not run_s or not steps_s:
        raise SystemExit(f"--job {spec!r}: expected LABEL=RUN_DIR@STEP,STEP,...")
    run = Path(run_s).resolve()
    if not run.exists():
        return recorded_snapshots(label, run, [int(s) for s in steps_s.split(",")], out, seed)
    try:
        rec = agents.read_record(run)
    except (OSError, ValueError) as e:
        raise SystemExit(f"--job {spec!r}: {e}") from None
    method, env = rec["method"], rec["env"]
    config = agents.agent_module(method).Config(**rec["config"])
    ego = method == "tdsg" and getattr(config, "low_inputs", None) == "ego_subgoal"
    deploy = {"ego_pool": "window"} if ego else {}
    table_rates = rates.load(rates_file)
    out = []
    for s in steps_s.split(","):
        step = int(s)
        path = run / "snapshots" / f"step_{step}"
        if not (path / "weights.safetensors").exists():
            raise SystemExit(f"--job {label}: no snapshot {path}")
        minutes = rates.equivalent_minutes(table_rates, method, stage_steps_at(method, config, step))
        out.append(Snapshot(label, method, env, step, path, minutes, deploy))
    return out


def _matches(rec: dict, snap: Snapshot, tasks: str, episodes: int, seed: int) -> bool:
    return (
        Path(rec.get("run", "")).resolve() == snap.path
        and rec.get("tasks") == tasks
        # random pairs record one episode per pair: their count is the episodes
        and (rec.get("episodes") if tasks == "random" else rec.get("episodes_per_task")) == episodes
        and rec.get("seed") == seed
        and (rec.get("deploy") or {}) == snap.deploy
    )


def evaluate(
    snap: Snapshot, tasks: str, episodes: int, seed: int, out: Path, reuse: list[Path], run: bool = True
) -> dict | None:
    """The evaluation's record: kept, reused, or (`run`) computed now; None if missing and not `run`."""
    dest = eval_file(out, snap.label, snap.step, tasks, seed)
    if dest.exists():
        rec = json.loads(dest.read_text())
        if not _matches(rec, snap, tasks, episodes, seed):
            raise SystemExit(f"{dest} holds another evaluation (run {rec.get('run')}): one label per job")
        return rec
    for d in reuse:
        for f in sorted(d.glob("*.json")):
            rec = json.loads(f.read_text())
            if isinstance(rec, dict) and _matches(rec, snap, tasks, episodes, seed):
                print(f"{snap.label} step {snap.step} {tasks}: reusing {f}")
                dest.write_text(f.read_text())
                return rec
    if not run:
        return None
    cmd = [sys.executable, "-m", "tdsg_ros.cli", "eval", str(snap.path), "--tasks", tasks,
           "--episodes", str(episodes), "--seed", str(seed), "--workers", "1", "--no-render",
           "--no-figure", "--out", str(dest)]  # fmt: skip
    for k, v in snap.deploy.items():
        cmd += ["--set", f"{k}={json.dumps(v)}"]
    subprocess.run(cmd, check=True, cwd=ROOT)
    return json.loads(dest.read_text())


def by_distance(env_name: str, rec: dict) -> list[tuple[int, int]]:
    """(successes, episodes) of an evaluation's episodes per DISTANCE_BINS of start-goal BFS cells."""
    from tdsg_learning import envs

    env = envs.make(env_name)
    maze = env.maze
    cells: dict[tuple[int, int], np.ndarray] = {}
    out = [[0, 0] for _ in DISTANCE_BINS]
    for ep in rec["episodes_detail"]:
        start, goal = tuple(ep["start_cell"]), tuple(ep["goal_cell"])
        if start not in cells:
            cells[start] = maze.bfs_distances(start)
        d = int(cells[start][goal])
        for i, (lo, hi) in enumerate(DISTANCE_BINS):
            if lo <= d <= hi:
                out[i][0] += int(ep["success"])
                out[i][1] += 1
    env.close()
    return [(a, b) for a, b in out]


SEED_SUFFIX = re.compile(r"-seed(\d+)$")  # a job label's training seed (none: seed 0)


def group_of(label: str) -> str:
    """The job a label is a training seed of: `medium-tdsg-seed1` and `medium-tdsg` are one job."""
    return SEED_SUFFIX.sub("", label)


def seed_of(label: str) -> int:
    match = SEED_SUFFIX.search(label)
    return int(match.group(1)) if match else 0


def seed_means(job_means: dict[tuple[str, str, str], list[tuple[str, str, float]]], tasks: list[str]) -> str:
    """Markdown: per job, the mean over its training seeds of each seed's mean over snapshots
    (only jobs with every snapshot evaluated), and each seed's figure."""
    head = "| env | job | method | seeds | " + " | ".join(f"{t} mean % | per seed" for t in tasks) + " |"
    lines = [head, "|---|---|---|---|" + "---|---|" * len(tasks)]
    for (env, group, method), vals in job_means.items():
        seeds = sorted({lab for lab, _, _ in vals})
        cells = []
        for t in tasks:
            v = [m for lab, task, m in vals if task == t]
            cells += [pct(float(np.mean(v))) if len(v) == len(seeds) else "not run",
                      " / ".join(pct(m) for m in v)]  # fmt: skip
        lines.append(f"| {env} | {group} | {method} | {len(seeds)} | " + " | ".join(cells) + " |")
    return "Mean over training seeds (each seed: the mean of its snapshots):\n\n" + "\n".join(lines) + "\n\n"


def margins(job_means: dict[tuple[str, str, str], list[tuple[str, str, float]]], tasks: list[str]) -> str:
    """Markdown: per env, TDSG's mean over seeds minus the best other method's, and per training
    seed TDSG minus the best other method of that seed (where both have it)."""
    lines = ["| env | " + " | ".join(f"{t}: TDSG − best other (mean) | per seed" for t in tasks) + " |",
             "|---|" + "---|---|" * len(tasks)]  # fmt: skip
    for env in sorted({e for e, _, _ in job_means}):
        per = {(m, seed_of(lab), t): v for (e, _, m), vals in job_means.items() if e == env
               for lab, t, v in vals}  # fmt: skip
        if not any(m == "tdsg" for m, _, _ in per) or len({m for m, _, _ in per}) < 2:
            continue
        cells = []
        for t in tasks:
            mean = {m: np.mean([v for (mm, _, tt), v in per.items() if mm == m and tt == t])
                    for m in {m for m, _, _ in per}}  # fmt: skip
            others = [v for m, v in mean.items() if m != "tdsg"]
            seeds = sorted({sd for m, sd, tt in per if m == "tdsg" and tt == t})
            paired = []
            for sd in seeds:
                rest = [v for (m, s2, tt), v in per.items() if m != "tdsg" and s2 == sd and tt == t]
                if rest:
                    paired.append(f"seed {sd}: {100 * (per[('tdsg', sd, t)] - max(rest)):+.1f}")
            cells += [f"{100 * (mean['tdsg'] - max(others)):+.1f}", ", ".join(paired)]
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    head = "Margins in points (best other: the other method with the highest figure):\n\n"
    return head + "\n".join(lines) + "\n\n"


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--job", action="append", required=True, metavar="LABEL=RUN_DIR@STEP,...",
                   help="a trained run and the snapshot steps to evaluate (repeatable)")  # fmt: skip
    p.add_argument("--rates", default=str(ROOT / "configs/rates/cpu-amd-epyc.json"),
                   help="rates file: the unit of work")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="evaluation seed: reset noise and random pairs")
    p.add_argument("--tasks", default="suite,random", help="comma-separated subset of suite,random")
    p.add_argument("--reuse", action="append", default=[],
                   help="a folder of earlier `tdsg eval` JSON to accept")  # fmt: skip
    p.add_argument("--existing-only", action="store_true",
                   help="table from the evaluations already there (missing ones: 'not run')")  # fmt: skip
    p.add_argument("--table", default="table.md", help="table file name under --out")
    p.add_argument("--out", default="docs/results/antmaze-equal-compute", help="where the JSON and table go")
    args = p.parse_args()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    reuse = [Path(r).resolve() for r in args.reuse]
    tasks = [(t, n) for t, n in TASKS if t in args.tasks.split(",")]
    jobs = [snapshots_of(spec, Path(args.rates), out, args.seed) for spec in args.job]
    labels = [snaps[0].label for snaps in jobs]
    if len(set(labels)) < len(labels):
        p.error(f"--job labels must differ (they name the evaluation files): {labels}")

    rows = ["| env | job | method | snapshot step | CPU-min (calibrated) | "
            + " | ".join(f"{t} % [95% CI] | falls" for t, _ in tasks) + " |",
            "|---|---|---|---|---|" + "---|---|" * len(tasks)]  # fmt: skip
    summary = ["| env | job | method | snapshots | CPU-min (last) | "
               + " | ".join(f"{t} mean % | min-max" for t, _ in tasks) + " |",
               "|---|---|---|---|---|" + "---|---|" * len(tasks)]  # fmt: skip
    bins = " | ".join(f"{lo}-{hi if hi < 99 else '…'} cells" for lo, hi in DISTANCE_BINS)
    distance = [
        f"| env | job | method | snapshot step | {bins} |",
        "|---|---|---|---|" + "---|" * len(DISTANCE_BINS),
    ]
    record = []
    job_means: dict[tuple[str, str, str], list[tuple[str, str, float]]] = {}
    for snaps in jobs:
        per_task: dict[str, list[float]] = {t: [] for t, _ in tasks}
        for snap in snaps:
            cells = []
            for t, n in tasks:
                r = evaluate(snap, t, n, args.seed, out, reuse, run=not args.existing_only)
                if r is None:
                    cells += ["not run", ""]
                    continue
                lo, hi = r["ci95"]
                per_task[t].append(r["success"])
                cells += [f"{pct(r['success'])} [{100 * lo:.0f}-{100 * hi:.0f}]", str(r["falls"])]
                record.append({"env": snap.env, "job": snap.label, "method": snap.method,
                               "step": snap.step, "minutes": round(snap.minutes, 2), "tasks": t,
                               "success": r["success"], "ci95": r["ci95"], "falls": r["falls"],
                               "episodes": r["episodes"]})  # fmt: skip
            rows.append(f"| {snap.env} | {snap.label} | {snap.method} | {snap.step} | {snap.minutes:.1f} | "
                        + " | ".join(cells) + " |")  # fmt: skip
        s0 = snaps[-1]
        if "random" in per_task:  # success by start-goal distance, the job's last snapshot
            last = evaluate(s0, "random", dict(TASKS)["random"], args.seed, out, reuse, run=False)
            counts = by_distance(s0.env, last) if last else []
            cells = [f"{pct(a / b) if b else '–'} ({a}/{b})" for a, b in counts] or ["not run"]
            distance.append(
                f"| {s0.env} | {s0.label} | {s0.method} | {s0.step} | " + " | ".join(cells) + " |"
            )
        cells = []
        for t, _ in tasks:
            v = np.array(per_task[t])
            if not len(v):
                cells += ["not run", ""]
                continue
            partial = f" (of {len(v)})" if len(v) < len(snaps) else ""  # --existing-only: some missing
            cells += [pct(v.mean()) + partial, f"{pct(v.min())}-{pct(v.max())}"]
            if not partial:
                job_means.setdefault((s0.env, group_of(s0.label), s0.method), []).append(
                    (s0.label, t, float(v.mean())))
        summary.append(f"| {s0.env} | {s0.label} | {s0.method} | {len(snaps)} | {s0.minutes:.1f} | "
                       + " | ".join(cells) + " |")  # fmt: skip
    text = (
        f"Work unit: {Path(args.rates).name} (calibrated CPU-minutes; gradient steps only). Evaluation seed "
        f"{args.seed}; suite = 5 tasks × 20 episodes, random = 200 pairs.\n\n"
        + seed_means(job_means, [t for t, _ in tasks])
        + margins(job_means, [t for t, _ in tasks])
        + "Mean over the evaluated snapshots:\n\n" + "\n".join(summary)
        + "\n\nPer snapshot:\n\n" + "\n".join(rows)
        + "\n\nRandom pairs by BFS distance from start to goal, each job's last snapshot (success % "
        "(successes/episodes)):\n\n" + "\n".join(distance) + "\n"
    )  # fmt: skip
    (out / args.table).write_text(text)
    (out / (Path(args.table).stem + ".json")).write_text(json.dumps(record, indent=1) + "\n")
    print(text)
    print(f"wrote {out / args.table}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
