"""Gradient steps per second of every training stage, per preset, and single-step policy latency.

    .venv/bin/python benchmarks/train.py                     # cpu and paper presets, pointmaze-medium data
    .venv/bin/python benchmarks/train.py --presets cpu --steps 200 --dataset data/pointmaze-medium.npz

For each preset: builds the agent's stages on the dataset (an oracle-collected
pointmaze dataset when --dataset is not given), runs the one-shot stages
(timed) and times `--steps` updates of each gradient stage after `--warmup`
untimed ones (networks are not trained to convergence: speed only). Then
trains a run directory with the preset's sizes but a handful of steps and
times `policy(obs, goal)` on one observation. Figures depend on the machine
load: the script prints `uptime`'s load average next to them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))


def load_average() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def oracle_dataset(env_name: str, trajectories: int, steps: int, seed: int = 0):
    from tdsg_fixtures import maze_dataset

    return maze_dataset(env_name, trajectories=trajectories, steps=steps, seed=seed)


def bench_stages(method: str, preset: str, env: str, data_obj, device: str, steps: int, warmup: int) -> dict:
    from tdsg_learning.data.sampling import GCDataset
    from tdsg_learning.training import trainer

    agent = trainer.agent_module(method)
    cfg = agent.config_for(preset, env)
    torch.manual_seed(0)
    data = GCDataset(data_obj.observations, data_obj.actions, data_obj.terminals, device=device, seed=0)
    nets = {k: v.to(device) for k, v in agent.build_networks(cfg, data.obs_dim, data.act_dim).items()}
    out: dict[str, dict] = {}
    for stage in agent.stages(cfg, data, nets):
        if stage.steps == 0:
            t0 = time.perf_counter()
            stage.run()
            out[stage.name] = {"one_shot_s": round(time.perf_counter() - t0, 3)}
            continue
        for _ in range(warmup):
            stage.update(stage.sample())
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        c0 = time.process_time()
        t_sample = 0.0
        for _ in range(steps):
            ts = time.perf_counter()
            batch = stage.sample()
            t_sample += time.perf_counter() - ts
            info = stage.update(batch)
        float(next(iter(info.values())))  # sync once, as the trainer does at log time
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        out[stage.name] = {
            "steps_per_s": round(steps / wall, 2),
            # Steps per second of this process's CPU time: what an otherwise idle machine would give
            # with --threads 1 (the wall-clock figure suffers from other users of the cores).
            "steps_per_cpu_s": round(steps / max(cpu, 1e-9), 2),
            "sample_ms": round(1000 * t_sample / steps, 3),
            "planned_steps": stage.steps,
            "planned_minutes": round(stage.steps / (steps / wall) / 60, 1),
            "planned_cpu_minutes": round(stage.steps / (steps / max(cpu, 1e-9)) / 60, 1),
        }
    return out


def bench_latency(method: str, preset: str, env: str, data_obj, repeats: int) -> dict:
    from tdsg_learning.training import policy, trainer

    agent = trainer.agent_module(method)
    cfg = agent.config_for(preset, env)
    short = {f: 5 for f in ("psi_steps", "vae_steps", "rl_steps", "steps") if hasattr(cfg, f)}
    cfg = dataclasses.replace(cfg, **short)
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        opts = trainer.TrainOptions(log_every=5, checkpoint_every=1000, progress=False, tensorboard=False)
        trainer.train(run, method, cfg, data_obj, env, preset, options=opts)
        pol = policy.load(run)
        obs = data_obj.observations[0]
        goal = data_obj.observations[-1]
        for _ in range(20):
            pol(obs, goal)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            pol(obs, goal)
            ts.append(time.perf_counter() - t0)
        tb = []
        batch_o = data_obj.observations[:64]
        batch_g = data_obj.observations[-64:]
        for _ in range(max(repeats // 10, 10)):
            t0 = time.perf_counter()
            pol(batch_o, batch_g)
            tb.append(time.perf_counter() - t0)
    ts_ms = 1000 * np.asarray(ts)
    return {
        "single_step_ms_median": round(float(np.median(ts_ms)), 3),
        "single_step_ms_p90": round(float(np.percentile(ts_ms, 90)), 3),
        "batch64_ms_median": round(float(1000 * np.median(tb)), 3),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--method", default="tdsg")
    ap.add_argument("--env", default="pointmaze-medium")
    ap.add_argument("--dataset", help="dataset file (default: collect a small one with the oracle)")
    ap.add_argument("--trajectories", type=int, default=40, help="oracle trajectories when no --dataset")
    ap.add_argument("--traj-steps", type=int, default=1001, help="steps per oracle trajectory")
    ap.add_argument("--steps", type=int, default=100, help="timed updates per gradient stage")
    ap.add_argument("--warmup", type=int, default=10, help="untimed updates first")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: best on a shared machine)")
    ap.add_argument("--latency-repeats", type=int, default=2000)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.dataset:
        from tdsg_learning.data import dataset as dataset_lib

        data_obj = dataset_lib.load(args.dataset)
        source = args.dataset
    else:
        data_obj = oracle_dataset(args.env, args.trajectories, args.traj_steps)
        source = f"oracle {args.trajectories}×{args.traj_steps} on {args.env}"
    print(
        f"dataset: {source} ({data_obj.observations.shape[0]} states); device {args.device}; "
        f"threads {args.threads}; torch {torch.__version__}"
    )
    results = {}
    for preset in args.presets:
        load_before = load_average()
        stages = bench_stages(args.method, preset, args.env, data_obj, args.device, args.steps, args.warmup)
        lat = (
            bench_latency(args.method, preset, args.env, data_obj, args.latency_repeats)
            if args.device == "cpu"
            else {}
        )
        results[preset] = {
            "stages": stages,
            "latency": lat,
            "load_before": load_before,
            "load_after": load_average(),
        }
        print(f"\n== {args.method} preset={preset}  (load avg before {load_before}, after {load_average()})")
        for name, r in stages.items():
            if "steps_per_s" in r:
                print(
                    f"  {name:14s} {r['steps_per_s']:8.1f} grad steps/s wall, "
                    f"{r['steps_per_cpu_s']:8.1f} per CPU-s "
                    f"(sampling {r['sample_ms']:.2f} ms/batch; {r['planned_steps']} steps ≈ "
                    f"{r['planned_minutes']} min wall, {r['planned_cpu_minutes']} min CPU)"
                )
            else:
                print(f"  {name:14s} one-shot {r['one_shot_s']:.2f} s")
        if lat:
            print(
                f"  policy latency: single step median {lat['single_step_ms_median']} ms "
                f"(p90 {lat['single_step_ms_p90']} ms), batch of 64 {lat['batch64_ms_median']} ms"
            )
    print("\n" + json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
