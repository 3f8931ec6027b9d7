"""Closed-loop rate and per-step compute latency of the deployed nodes (lockstep, separate processes).

Runs `tdsg ros eval` machinery without recording: sim_bridge, planner and controller as
three processes over DDS (FastDDS, localhost), one step per command. Prints the loop rate
(steps/s across the three processes; target >= 200) and the planner's and controller's
compute time per callback, p50/p99 (target p99 <= 2 ms), next to the machine load.

    python benchmarks/ros_loop.py [--run RUN | --preset cpu --env pointmaze-giant] [--steps-per-episode 300]

Without --run a TDSG run is trained first on a small oracle dataset: the tiny preset (~10 s), or
with --preset the networks of that preset for a few hundred steps (latency depends on sizes only).
The planner publishes its RViz markers unless --no-markers (as in `tdsg ros eval`, which
turns them off).
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
from pathlib import Path

# Steps per stage of the run --preset trains when no --run is given: latency depends on the
# network sizes only, so a few hundred steps at the preset's sizes stand in for a trained run.
PRESET_STEPS = 300


def tiny_run(out: Path, env_name: str, preset: str = "tiny") -> Path:
    import numpy as np
    import torch

    from tdsg_learning import envs
    from tdsg_learning.agents import tdsg
    from tdsg_learning.data.dataset import Dataset
    from tdsg_learning.envs.oracle import WaypointOracle
    from tdsg_learning.training import trainer

    torch.set_num_threads(1)
    env = envs.make(env_name, seed=0)
    oracle = WaypointOracle(env, noise=0.5, rng=np.random.default_rng(0))
    obs_l, act_l, term_l = [], [], []
    for _ in range(10):
        obs = env.reset()
        for t in range(200):
            a = oracle.action(obs)
            obs_l.append(obs)
            act_l.append(a)
            term_l.append(float(t == 199))
            obs = env.step(a).obs
    data = Dataset(
        np.array(obs_l, np.float32),
        np.array(act_l, np.float32),
        np.array(term_l, np.float32),
        {"env": env_name, "observation_fields": env.observation_fields},
    )
    n = PRESET_STEPS
    steps = {} if preset == "tiny" else dict(psi_steps=n, vae_steps=n, rl_steps=n)
    cfg = tdsg.config_for(preset, env_name, anchor_delta=3.0, **steps)
    trainer.train(
        out,
        "tdsg",
        cfg,
        data,
        env_name,
        preset,
        options=trainer.TrainOptions(progress=False, tensorboard=False, log_every=100),
    )
    return out


def latency(log: Path) -> dict[str, float]:
    for line in log.read_text().splitlines():
        if line.startswith("LATENCY "):
            return {k: float(v) for k, v in re.findall(r"(\w+)=([0-9.]+)", line)}
    raise RuntimeError(f"no LATENCY line in {log}")


def trial(run: Path, steps: int, markers: bool, tmp: Path) -> dict[str, float]:
    """One closed-loop measurement with the tdsg_ros on sys.path (this tree, or --compare's)."""
    from tdsg_ros.system import ros_eval

    logs = tmp / "logs"
    cfg = ros_eval.RosEvalConfig(
        run=str(run),
        episodes=1,
        max_steps=steps,
        record="",
        out=str(tmp / "eval-ros.json"),
        log_dir=str(logs),
        progress=False,
        report_latency=True,
        node_params={"planner": {"markers": markers}},
    )
    summary = ros_eval.evaluate(cfg)
    out = {"steps_per_s": summary["steps_per_s"], "steps": summary["steps"], "load1": os.getloadavg()[0]}
    for node in ("planner", "controller"):
        for k, v in latency(logs / f"{node}.log").items():
            out[f"{node}_{k}"] = v
    return out


def _print(name: str, r: dict[str, float]) -> None:
    print(
        f"{name}: {r['steps_per_s']:.0f} steps/s over {int(r['steps'])} steps (target >= 400); "
        f"planner p50 {r['planner_p50_ms']:.3f} p99 {r['planner_p99_ms']:.3f} ms (target p99 <= 1.5)"
        + (f", cpu p99 {r['planner_cpu_p99_ms']:.3f}" if "planner_cpu_p99_ms" in r else "")
        + f"; controller p50 {r['controller_p50_ms']:.3f} p99 {r['controller_p99_ms']:.3f} ms; "
        f"load {r['load1']:.2f}",
        flush=True,
    )


def compare(run: Path, other: Path, repeats: int, steps: int, markers: bool) -> None:
    """Interleaved trials of `other` (an older checkout) and this tree, each in its own process."""
    import json
    import statistics
    import subprocess
    import sys

    here = Path(__file__).resolve().parents[1]
    results: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
    for k in range(repeats):
        for name, tree in (("before", other), ("after", here)):
            script = str(Path(__file__).resolve())
            args = [sys.executable, script, "--trial", "--run", str(run), "--steps-per-episode", str(steps)]
            # cwd too: the nodes start as `python -m tdsg_ros.nodes.X`, which puts the cwd first on sys.path.
            env = dict(os.environ, PYTHONPATH=str(tree))
            res = subprocess.run(args + (["--no-markers"] if not markers else []), env=env, cwd=tree,
                                 capture_output=True, text=True, timeout=600)  # fmt: skip
            if res.returncode != 0:
                raise RuntimeError(f"{name} trial failed:\n{res.stdout[-2000:]}{res.stderr[-2000:]}")
            r = json.loads(res.stdout.strip().splitlines()[-1])
            results[name].append(r)
            _print(f"[{k + 1}/{repeats}] {name:6s} ({tree})", r)
    print("median over the trials:")
    for name, rows in results.items():
        med = {key: statistics.median(r[key] for r in rows) for key in rows[0] if all(key in r for r in rows)}
        _print(f"  {name}", med)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", default=None, help="run directory (default: train a tiny one)")
    parser.add_argument("--env", default="pointmaze-medium", help="env (without --run)")
    parser.add_argument("--preset", default="tiny",
                        help="without --run: the network sizes of the run trained first (tiny; cpu = the "
                        f"cpu preset's 2x256 nets, {PRESET_STEPS} steps per stage)")  # fmt: skip
    parser.add_argument("--steps-per-episode", type=int, default=300, help="step limit per episode (300)")
    parser.add_argument("--no-markers", action="store_true", help="planner without RViz markers")
    parser.add_argument("--compare", default=None, metavar="TREE",
                        help="also measure another checkout (e.g. `git archive BASE | tar -x -C TREE`), "
                        "interleaved with this one, and print both")  # fmt: skip
    parser.add_argument("--repeats", type=int, default=3, help="with --compare: trials per tree (3)")
    # One trial printing one JSON line (what --compare runs per tree).
    parser.add_argument("--trial", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

    markers = not args.no_markers
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(args.run) if args.run else tiny_run(Path(tmp) / "tiny", args.env, args.preset)
        if args.trial:
            import json

            print(json.dumps(trial(run, args.steps_per_episode, markers, Path(tmp))))
            return
        if args.compare:
            compare(run, Path(args.compare).resolve(), args.repeats, args.steps_per_episode, markers)
        else:
            r = trial(run, args.steps_per_episode, markers, Path(tmp))
            _print(f"closed loop (lockstep, 3 processes over DDS, markers {'on' if markers else 'off'})", r)
        one, five, fifteen = os.getloadavg()
        print(f"machine load (1/5/15 min): {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
