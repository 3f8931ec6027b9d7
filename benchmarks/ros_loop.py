"""Closed-loop rate and per-step compute latency of the deployed nodes (lockstep, over DDS).

Runs `tdsg ros eval` machinery without recording: the sim_bridge process and the planner
and controller composed in one `agent` process (--separate: a process each), over DDS
(FastDDS, localhost), one step per command, while the driver waits for the episode's end.
Prints the loop rate (steps/s; issue 14's target >= 400) and the planner's and controller's
time per callback, wall and thread CPU, p50/p99 (target planner wall p99 <= 1.5 ms), next
to the machine's load, busy and steal share over the trial.

    python benchmarks/ros_loop.py [--run RUN | --preset cpu --env pointmaze-giant] [--trials N]
    python benchmarks/ros_loop.py --run RUN --compare TREE [--repeats 3]
    python benchmarks/ros_loop.py --run RUN --compare-layouts [--repeats 3]

Without --run a TDSG run is trained first on a small oracle dataset: the tiny preset (~10 s), or
with --preset the networks of that preset for a few hundred steps (latency depends on sizes only).
The planner publishes its RViz markers unless --no-markers (as in `tdsg ros eval`, which
turns them off). One trial says little on a shared VM: --trials N prints the spread and how
many trials met both targets.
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
TARGET_STEPS_PER_S = 400  # issue 14 item 5, on the 2-core VM
TARGET_PLANNER_P99_MS = 1.5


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
        tdsg,
        cfg,
        data,
        env_name,
        preset,
        options=trainer.TrainOptions(progress=False, tensorboard=False, log_every=100),
    )
    return out


def latency(logs: Path, node: str) -> dict[str, float]:
    """The node's `LATENCY <node> ...` line, from its own log or the composed agent's."""
    for name in (node, "agent"):
        log = logs / f"{name}.log"
        if not log.is_file():
            continue
        for line in log.read_text().splitlines():
            if line.startswith(f"LATENCY {node} "):
                return {k: float(v) for k, v in re.findall(r"(\w+)=([0-9.]+)", line)}
    raise RuntimeError(f"no LATENCY {node} line in {logs}")


def cpu_jiffies() -> tuple[int, int, int] | None:
    """(total, idle, steal) CPU time of the whole machine from /proc/stat (None off Linux).

    Steal is time the hypervisor gave this VM's cores to someone else: a loop whose processes
    wait for a core pays for it in wall time, so each trial reports it beside its figures."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    steal = fields[7] if len(fields) > 7 else 0
    return sum(fields[:8]), idle, steal


def trial(run: Path, steps: int, markers: bool, tmp: Path, separate: bool = False) -> dict[str, float]:
    """One closed-loop measurement with the tdsg_ros on sys.path (this tree, or --compare's)."""
    from tdsg_ros.system import ros_eval

    logs = tmp / "logs"
    # Only when asked: a tree from before the composed agent has no `compose` (and runs separate).
    layout = {"compose": False} if separate else {}
    cfg = ros_eval.RosEvalConfig(
        **layout,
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
    before = cpu_jiffies()
    summary = ros_eval.evaluate(cfg)
    after = cpu_jiffies()
    out = {"steps_per_s": summary["steps_per_s"], "steps": summary["steps"], "load1": os.getloadavg()[0]}
    if before and after and after[0] > before[0]:
        total = after[0] - before[0]  # over the whole trial, node start-up included
        out["busy_pct"] = 100.0 * (total - (after[1] - before[1])) / total
        out["steal_pct"] = 100.0 * (after[2] - before[2]) / total
    for node in ("planner", "controller"):
        for k, v in latency(logs, node).items():
            out[f"{node}_{k}"] = v
    return out


def _print(name: str, r: dict[str, float]) -> None:
    print(
        f"{name}: {r['steps_per_s']:.0f} steps/s over {int(r['steps'])} steps (target >= 400); "
        f"planner p50 {r['planner_p50_ms']:.3f} p99 {r['planner_p99_ms']:.3f} ms (target p99 <= 1.5)"
        + (f", cpu p99 {r['planner_cpu_p99_ms']:.3f}" if "planner_cpu_p99_ms" in r else "")
        + f"; controller p50 {r['controller_p50_ms']:.3f} p99 {r['controller_p99_ms']:.3f} ms; "
        f"load {r['load1']:.2f}"
        + (f", cpu busy {r['busy_pct']:.0f}% steal {r['steal_pct']:.1f}%" if "steal_pct" in r else ""),
        flush=True,
    )


def met(r: dict[str, float]) -> bool:
    """Whether a trial meets issue 14's targets: >= 400 steps/s and planner wall p99 <= 1.5 ms."""
    return r["steps_per_s"] >= TARGET_STEPS_PER_S and r["planner_p99_ms"] <= TARGET_PLANNER_P99_MS


def repeat(run: Path, trials: int, steps: int, markers: bool, tmp: Path, separate: bool) -> None:
    """`trials` measurements of this tree in a row, each with fresh nodes, and their spread."""
    import statistics

    rows = []
    for k in range(trials):
        (tmp / f"trial{k}").mkdir()
        rows.append(trial(run, steps, markers, tmp / f"trial{k}", separate))
        _print(f"[{k + 1}/{trials}] closed loop", rows[-1])
    for key, unit in (("steps_per_s", "steps/s"), ("planner_p99_ms", "ms planner p99"),
                      ("controller_p99_ms", "ms controller p99")):  # fmt: skip
        vals = [r[key] for r in rows]
        print(f"{unit}: median {statistics.median(vals):.3g}, min {min(vals):.3g}, max {max(vals):.3g}")
    print(f"{sum(met(r) for r in rows)} of {trials} trials met both targets "
          f"(>= {TARGET_STEPS_PER_S} steps/s, planner p99 <= {TARGET_PLANNER_P99_MS} ms)")  # fmt: skip


Arm = tuple[str, Path, list[str]]  # name, tree, extra flags of its --trial runs


def compare(run: Path, arms: list[Arm], repeats: int, steps: int, markers: bool) -> None:
    """Interleaved trials of each arm (name, tree, extra --trial flags), each in its own process."""
    import json
    import statistics
    import subprocess
    import sys

    results: dict[str, list[dict[str, float]]] = {name: [] for name, _, _ in arms}
    for k in range(repeats):
        for name, tree, extra in arms:
            script = str(Path(__file__).resolve())
            args = [sys.executable, script, "--trial", "--run", str(run), "--steps-per-episode", str(steps)]
            args += extra + (["--no-markers"] if not markers else [])
            # cwd too: the nodes start as `python -m tdsg_ros.nodes.X`, which puts the cwd first on sys.path.
            env = dict(os.environ, PYTHONPATH=str(tree))
            res = subprocess.run(args, env=env, cwd=tree, capture_output=True, text=True, timeout=600)
            if res.returncode != 0:
                raise RuntimeError(f"{name} trial failed:\n{res.stdout[-2000:]}{res.stderr[-2000:]}")
            r = json.loads(res.stdout.strip().splitlines()[-1])
            results[name].append(r)
            _print(f"[{k + 1}/{repeats}] {name:8s} ({tree})", r)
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
    parser.add_argument("--compare-layouts", action="store_true",
                        help="this tree twice, interleaved: planner and controller as two processes "
                        "(--separate) and composed in one agent process (the default)")  # fmt: skip
    parser.add_argument("--separate", action="store_true",
                        help="this tree's planner and controller as two processes")  # fmt: skip
    parser.add_argument("--repeats", type=int, default=3, help="with --compare: trials per tree (3)")
    parser.add_argument("--trials", type=int, default=1,
                        help="without --compare: trials in a row, then their spread (1)")  # fmt: skip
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

            print(json.dumps(trial(run, args.steps_per_episode, markers, Path(tmp), args.separate)))
            return
        here = Path(__file__).resolve().parents[1]
        mine = ["--separate"] if args.separate else []
        if args.compare or args.compare_layouts:
            if args.compare_layouts:
                arms = [("separate", here, ["--separate"]), ("composed", here, [])]
            else:  # the other tree runs its own default layout
                arms = [("before", Path(args.compare).resolve(), []), ("after", here, mine)]
            compare(run, arms, args.repeats, args.steps_per_episode, markers)
        elif args.trials > 1:
            repeat(run, args.trials, args.steps_per_episode, markers, Path(tmp), args.separate)
        else:
            r = trial(run, args.steps_per_episode, markers, Path(tmp), args.separate)
            layout = "planner, controller" if args.separate else "agent (planner + controller)"
            _print(f"closed loop (sim_bridge + {layout}, markers {'on' if markers else 'off'})", r)
        one, five, fifteen = os.getloadavg()
        print(f"machine load (1/5/15 min): {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
