"""TDSG's `direct_goal` on trained runs: success with and without it, on the same snapshots.

`direct_goal` is a deployment setting (the Policy reads it; training does not), so its effect is
measured on runs that already exist, e.g. docs/results/table1-equal-time's TDSG jobs: each run's
last `--snapshots` snapshots are evaluated on each task set with direct_goal false (the paper's
policy) and true (the default), with `evaluation.evaluate` and the table's protocol (suite 5 × 20
episodes, random and far 100 pairs, seed 0). Evaluations already written under --out are reused,
so an interrupted call continues where it stopped.

    .venv/bin/python benchmarks/direct_goal.py RUN [RUN ...] --out docs/results/direct-goal

Writes OUT/evals/<run label>/<snapshot>-<tasks>-direct_goal=<bool>.json and OUT/table.md (mean over
the snapshots, Wilson 95% interval of the pooled episodes, the CPU it ran on), and prints the table.
The table holds every evaluation under OUT/evals, so runs evaluated by earlier calls (whose run
directories may be gone) stay in it; with no RUN the call only rebuilds it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from tdsg_learning.util.hardware import hardware

SETTINGS = (False, True)
EPISODES = {"suite": 20, "random": 100, "far": 100}  # the table's protocol (per task for the suite)


def snapshots(run: Path, last: int) -> list[Path]:
    snaps = sorted((run / "snapshots").glob("step_*"), key=lambda p: int(p.name.split("_")[1]))
    if not snaps:
        raise SystemExit(f"{run}: no snapshots/step_* (not a trained run)")
    return snaps[-last:]


def label(run: Path) -> str:
    """dataset/method/seed of a bench job directory, else the directory name."""
    parts = run.resolve().parts
    return "/".join(parts[-3:]) if len(parts) >= 3 and parts[-1].startswith("seed") else run.name


def evaluate_once(snap: Path, env: str, task_set: str, direct: bool, out: Path) -> dict[str, Any]:
    from tdsg_learning.evaluation import evaluate

    if out.is_file():
        return json.loads(out.read_text())
    report = evaluate.evaluate(
        snap, env, task_set=task_set, episodes=EPISODES[task_set], workers=1, seed=0,
        render=False, figure=False, out=out, deploy={"direct_goal": direct}, show_progress=False,
    )  # fmt: skip
    return report


def table(rows: list[dict[str, Any]], hw: dict[str, Any], command: str) -> str:
    from tdsg_learning.evaluation.stats import wilson_interval

    lines = [
        "# TDSG direct_goal on trained runs",
        "",
        f"- command: `{command}`",
        "- every evaluation under evals/ (earlier calls' included);"
        " protocol: each run's last snapshots, evaluated with `direct_goal` false and true; suite ="
        " 5 tasks × 20 episodes, random / far = 100 pairs ≥ 6 / ≥ 15 BFS cells apart (seed 0);"
        " success = mean over the snapshots [Wilson 95% interval of the pooled episodes]; per"
        " snapshot in the last column",
        f"- hardware: {hw['cpu']}, {hw['cores']} cores, torch {hw['torch']}; one worker per evaluation",
        "",
        "| run | tasks | direct_goal | success (%) | per snapshot |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        k, n = sum(r["successes"]), sum(r["episodes"])
        lo, hi = wilson_interval(k, n)
        mean = (
            100 * sum(s / e for s, e in zip(r["successes"], r["episodes"], strict=True)) / len(r["episodes"])
        )
        cell = f"{mean:.1f} [{100 * lo:.0f}–{100 * hi:.0f}]"
        per = " ".join(f"{100 * s / e:.0f}" for s, e in zip(r["successes"], r["episodes"], strict=True))
        lines.append(f"| {r['run']} | {r['tasks']} | {str(r['direct']).lower()} | {cell} | {per} |")
    return "\n".join(lines) + "\n"


TASK_ORDER = ("suite", "random", "far")


def evaluate_runs(runs: list[Path], out: Path, last: int) -> None:
    """Evaluate each run's last `last` snapshots both ways (existing evaluations are kept)."""
    from tdsg_learning import agents
    from tdsg_learning.envs import tasks
    from tdsg_learning.training import rundir

    for run in runs:
        record = agents.read_record(run)  # checked: errors name the file
        # Asked of the method, not matched on its name: only a method that deploys direct_goal applies.
        if "direct_goal" not in getattr(agents.agent_module(record["method"]), "DEPLOYMENT_FIELDS", ()):
            raise SystemExit(f"{run / rundir.CONFIG}: method {record.get('method')!r} has no direct_goal")
        env = record["env"]
        for task_set in tasks.task_sets_of(env):
            for direct in SETTINGS:
                for snap in snapshots(run, last):
                    t0 = time.monotonic()
                    name = f"{snap.name}-{task_set}-direct_goal={str(direct).lower()}.json"
                    rep = evaluate_once(snap, env, task_set, direct, out / "evals" / label(run) / name)
                    took = time.monotonic() - t0
                    print(f"{label(run)} {snap.name} {task_set} direct_goal={direct}: "
                          f"{100 * rep['success']:.0f}% ({took:.0f} s)", flush=True)  # fmt: skip


def collect_rows(out: Path) -> list[dict[str, Any]]:
    """One row per (run, task set, setting) from every evaluation under OUT/evals, this call's and
    earlier ones' (whose run directories may be gone), snapshots in step order."""
    groups: dict[tuple[str, str, bool], list[tuple[int, dict[str, Any]]]] = {}
    root = out / "evals"
    for f in root.rglob("step_*-direct_goal=*.json"):
        snap, task_set, setting = f.stem.rsplit("-", 2)
        direct = setting.split("=", 1)[1] == "true"
        run = f.parent.relative_to(root).as_posix()
        step = int(snap.split("_")[1])
        groups.setdefault((run, task_set, direct), []).append((step, json.loads(f.read_text())))
    rows = []
    for (run, task_set, direct), evals in sorted(
        groups.items(), key=lambda kv: (kv[0][0], TASK_ORDER.index(kv[0][1]), kv[0][2])
    ):
        evals.sort(key=lambda se: se[0])
        rows.append({
            "run": run, "tasks": task_set, "direct": direct,
            "successes": [int(round(r["success"] * r["episodes"])) for _, r in evals],
            "episodes": [int(r["episodes"]) for _, r in evals],
        })  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="*", type=Path,
                   help="trained TDSG runs (with snapshots/); none: only rebuild the table")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="output directory (evals/ and table.md)")
    p.add_argument("--snapshots", type=int, default=3, help="last snapshots per run (3, the table's)")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    evaluate_runs(args.runs, args.out, args.snapshots)
    command = "python benchmarks/direct_goal.py " + " ".join(sys.argv[1:] if argv is None else argv)
    text = table(collect_rows(args.out), hardware(), command)
    (args.out / "table.md").write_text(text)
    print(text)
    print(f"wrote {args.out / 'table.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
