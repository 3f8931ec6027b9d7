"""Closed-loop rate and per-step compute latency of the deployed nodes (lockstep, separate processes).

Runs `tdsg ros eval` machinery without recording: sim_bridge, planner and controller as
three processes over DDS (FastDDS, localhost), one step per command. Prints the loop rate
(steps/s across the three processes; target >= 200) and the planner's and controller's
compute time per callback, p50/p99 (target p99 <= 2 ms), next to the machine load.

    python benchmarks/ros_loop.py [--run RUN] [--steps-per-episode 300]

Without --run a tiny-preset TDSG run is trained first on a small oracle dataset (~10 s).
The planner publishes its per-step RViz subgoal marker unless --no-markers (as in
`tdsg ros eval`, which turns markers off).
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
from pathlib import Path


def tiny_run(out: Path, env_name: str) -> Path:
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
    cfg = tdsg.config_for("tiny", env_name, anchor_delta=3.0)
    trainer.train(
        out,
        "tdsg",
        cfg,
        data,
        env_name,
        "tiny",
        options=trainer.TrainOptions(progress=False, tensorboard=False, log_every=100),
    )
    return out


def latency(log: Path) -> dict[str, float]:
    for line in log.read_text().splitlines():
        if line.startswith("LATENCY "):
            return {k: float(v) for k, v in re.findall(r"(\w+)=([0-9.]+)", line)}
    raise RuntimeError(f"no LATENCY line in {log}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", default=None, help="run directory (default: train a tiny one)")
    parser.add_argument("--env", default="pointmaze-medium", help="env (with the tiny run)")
    parser.add_argument("--steps-per-episode", type=int, default=300, help="step limit per episode (300)")
    parser.add_argument("--no-markers", action="store_true", help="planner without RViz markers")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from tdsg_ros.system import ros_eval

    with tempfile.TemporaryDirectory() as tmp:
        run = Path(args.run) if args.run else tiny_run(Path(tmp) / "tiny", args.env)
        logs = Path(tmp) / "logs"
        cfg = ros_eval.RosEvalConfig(
            run=str(run),
            episodes=1,
            max_steps=args.steps_per_episode,
            record="",
            out=str(Path(tmp) / "eval-ros.json"),
            log_dir=str(logs),
            progress=False,
            report_latency=True,
            node_params={"planner": {"markers": not args.no_markers}},
        )
        summary = ros_eval.evaluate(cfg)
        load = os.getloadavg()
        print(
            f"closed loop (lockstep, 3 processes over DDS, planner markers "
            f"{'off' if args.no_markers else 'on'}): {summary['steps_per_s']:.0f} steps/s over "
            f"{summary['steps']} steps (target >= 200)"
        )
        for node in ("planner", "controller"):
            s = latency(logs / f"{node}.log")
            print(
                f"{node} compute per step: p50 {s['p50_ms']:.3f} ms, p99 {s['p99_ms']:.3f} ms, "
                f"max {s['max_ms']:.2f} ms over {int(s['n'])} callbacks (target p99 <= 2 ms)"
            )
        print(
            f"machine load (1/5/15 min): {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores"
        )


if __name__ == "__main__":
    main()
