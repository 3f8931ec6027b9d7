"""What limits the ant: a low level alone, handed the BFS waypoint one cell ahead (issue 28 item 1).

    .venv/bin/python benchmarks/antmaze_diagnosis.py --data-noisy data/am-n020.npz \\
        --data-quiet data/am-n004.npz --runs runs/diag --out docs/results/antmaze-diagnosis

A short-horizon goal-conditioned BC (GCBC with Geom(1 − γ) goals, γ = 0.97: a goal ~33 steps,
about one 4 m cell, ahead) is the cheapest low level there is: it learns nothing but "walk toward
this nearby state". It is trained on
  - the noisy data (the collector's torque noise before it was stated in OGBench's units: σ = 0.2
    on gymnasium's gear-150 actions, 1.9 falls per 1000 steps), raw observations;
  - the quiet data (OGBench's torque noise: σ = 0.04, 0.8 falls per 1000 steps), raw observations;
  - the quiet data with observation normalisation (obs_norm);
  - the quiet data with torso-frame inputs (ego_inputs: the expert's view of the body, the goal's
    direction and distance in the torso frame);
and each run's snapshots (100k, 200k, 300k steps at batch 256) drive the ant through the medium
suite with the BFS waypoint one cell ahead as the goal (`tdsg diagnose --modes waypoint --k 1`,
8 episodes per task = 40), falls counted. Which of samples, data noise or input scaling moves the
figure says which cause dominates. Resumable: finished runs and diagnoses are kept.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = "antmaze-medium"
STEPS, EVERY = 300_000, 100_000
RUNS = [  # (name, dataset, input option: raw observations, obs_norm or ego_inputs)
    ("noisy-raw", "noisy", "raw"),
    ("quiet-raw", "quiet", "raw"),
    ("quiet-norm", "quiet", "obs_norm"),
    ("quiet-ego", "quiet", "ego_inputs"),
    ("noisy-ego", "noisy", "ego_inputs"),
]


def train(name: str, data: str, inputs: str, runs: Path) -> Path:
    out = runs / f"gcbc-short-{name}"
    cmd = [
        sys.executable, "-m", "tdsg_learning.experiments.job", "train-job", "--method", "gcbc",
        "--dataset", data, "--env", ENV, "--preset", "cpu", "--seed", "0", "--out", str(out),
        "--snapshots", str(STEPS // EVERY), "--snapshot-every", str(EVERY), "--threads", "1",
        "--no-time-budget", "--no-progress", "--set", f"steps={STEPS}", "--set", "actor_geom_sample=true",
        "--set", "discount=0.97", "--set", f"obs_norm={str(inputs == 'obs_norm').lower()}",
        *(["--set", "ego_inputs=true"] if inputs == "ego_inputs" else []),
    ]  # fmt: skip
    subprocess.run(cmd, check=True, cwd=ROOT)
    return out


def diagnose(snap: Path, out: Path) -> dict:
    if not out.exists():
        cmd = [sys.executable, "-m", "tdsg_ros.cli", "diagnose", str(snap), "--modes", "waypoint", "--k", "1",
               "--tasks", "suite", "--episodes", "8", "--pairs", "50", "--out", str(out)]  # fmt: skip
        subprocess.run(cmd, check=True, cwd=ROOT)
    return json.loads(out.read_text())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data-noisy", required=True, help="antmaze-medium-navigate collected with --noise 1.0")
    p.add_argument("--data-quiet", required=True,
                   help="antmaze-medium-navigate collected with the default noise")  # fmt: skip
    p.add_argument("--runs", default="runs/diag", help="run directories (kept out of git)")
    p.add_argument("--out", default="docs/results/antmaze-diagnosis", help="where the JSON and table go")
    p.add_argument("--only", default=None, help="comma-separated run names to do now")
    p.add_argument("--table-only", action="store_true",
                   help="train and diagnose nothing: tabulate the diagnoses already written")  # fmt: skip
    args = p.parse_args()
    data = {"noisy": args.data_noisy, "quiet": args.data_quiet}
    runs, out = Path(args.runs).resolve(), Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, which, inputs in RUNS:
        if args.only and name not in args.only.split(","):
            continue
        if args.table_only:
            found = sorted(out.glob(f"{name}-step*.json"), key=lambda f: int(f.stem.rsplit("step", 1)[1]))
            snaps = [(int(f.stem.rsplit("step", 1)[1]), f) for f in found]
        else:
            run = train(name, str(Path(data[which]).resolve()), inputs, runs)
            done = json.loads((run / "bench_done.json").read_text())
            snaps = [(step, out / f"{name}-step{step}.json") for step, _ in done["snapshots"]]
            for (_, path), (_, snap) in zip(snaps, done["snapshots"], strict=True):
                diagnose(run / "snapshots" / Path(snap).name, path)
        for step, path in snaps:
            rep = json.loads(path.read_text())
            m = rep["modes"]["waypoint"]
            rows.append((name, which, inputs, step, m["successes"], rep["episodes"], m["falls"],
                         m["mean_final_distance"]))  # fmt: skip
    table = ["| run | data | inputs | steps | one-cell waypoints: success | falls "
             "| mean final distance (m) |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, which, inputs, step, k, n, falls, dist in rows:
        table.append(f"| {name} | {which} | {inputs} | {step // 1000}k | {k}/{n} ({100 * k / n:.0f}%) | "
                     f"{falls}/{n} | {dist:.2f} |")  # fmt: skip
    (out / "table.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))
    print(f"wrote {out / 'table.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
