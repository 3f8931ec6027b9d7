"""Gradient steps per second of every training stage, reference and fast path, and policy latency.

    .venv/bin/python benchmarks/train.py                 # cpu and paper presets, TDSG, pointmaze-medium
    .venv/bin/python benchmarks/train.py --presets cpu --methods all --steps 200
    .venv/bin/python benchmarks/train.py --presets cpu --steps 200 --dataset data/pointmaze-medium.npz
    .venv/bin/python benchmarks/train.py --presets cpu --methods gcbc --encoder small impala \
        --dataset /tmp/cam.npz --env visual-pointmaze-medium      # camera frames (issue 32)

For each preset and method: builds the agent twice on the same dataset and seed, once with the
reference update (`fast=False`: eager zero_grad/backward/Adam.step, the path every agent used
before the fast one) and once with the preset's default (`fast=True` except for `tiny`: the
compiled update of updates.make_update), runs the one-shot stages (timed) and then, per gradient
stage, times the first update of each path (the fast path compiles there: reported as compile
time), `--warmup` untimed updates, and `--steps` timed updates of each path in `--rounds`
alternating rounds, so that changes in the machine's load hit both paths alike. It prints
old steps/s, new steps/s and their ratio (wall clock and per CPU-second of this process).
Networks are not trained to convergence: speed only. Then trains a run directory with the
preset's sizes but a handful of steps and times `policy(obs, goal)` on one observation.
Figures depend on the machine load: the script prints `uptime`'s load average next to them.
`--encoder KIND ...` (a dataset with `images`, e.g. a converted `tdsg collect --camera` bag) times
the methods that have the option with each image encoder (`--set encoder=KIND`), frames included.

    .venv/bin/python benchmarks/train.py --profile --methods all --presets cpu --out docs/performance/profile
    .venv/bin/python benchmarks/train.py --compare /tmp/base --methods all --presets cpu --rounds 6

`--profile`: CPU milliseconds per step of every phase (sampling, forward, backward, optimizer,
target updates, the logged values' readback), steps per CPU-second and fp32 GFLOP/s, per method,
stage and path; `--out PREFIX` writes PREFIX.json and PREFIX.md. `--compare TREE`: this tree
against another checkout (e.g. `git worktree add /tmp/base a46f55f`), one worker process per tree
run alternately in `--rounds` paired trials, steps per CPU-second of each (benchmarks/train_profile.py).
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
sys.path.insert(0, str(Path(__file__).resolve().parent))  # train_profile


def load_average() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def oracle_dataset(env_name: str, trajectories: int, steps: int, seed: int = 0):
    from tdsg_fixtures import maze_dataset

    return maze_dataset(env_name, trajectories=trajectories, steps=steps, seed=seed)


def _sync(info: dict, device: str) -> None:
    """Wait for the step's work (the trainer syncs like this at log time)."""
    if info:
        float(next(iter(info.values())))
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def bench_stages(
    method: str,
    preset: str,
    env: str,
    data_obj,
    device: str,
    steps: int,
    warmup: int,
    rounds: int = 5,
    compare: bool = True,
    also_fp32: bool = False,
    overrides: dict | None = None,
) -> dict:
    """Per stage: one-shot seconds, or old/new steps per second of the gradient stage (see module doc)."""
    from tdsg_learning.agents import agent_module
    from tdsg_learning.data.sampling import GCDataset
    from tdsg_learning.nn import cnn

    agent = agent_module(method)
    new_cfg = cnn.with_image_shape(agent.config_for(preset, env, **(overrides or {})), data_obj, method)
    images = data_obj.images if cnn.uses_images(new_cfg) else None  # a camera config reads the frames
    cfgs = {"new": new_cfg}
    if compare:
        cfgs = {"old": dataclasses.replace(new_cfg, fast=False), **cfgs}
    if also_fp32 and getattr(new_cfg, "bf16_matmul", False):
        cfgs["fp32"] = dataclasses.replace(new_cfg, bf16_matmul=False)  # the fast path, float32 matmuls
    built = {}
    for path, cfg in cfgs.items():
        torch.manual_seed(0)
        data = GCDataset(data_obj.observations, data_obj.actions, data_obj.terminals, device=device, seed=0,
                         images=images)  # fmt: skip
        nets = {k: v.to(device) for k, v in agent.build_networks(cfg, data.obs_dim, data.act_dim).items()}
        built[path] = agent.stages(cfg, data, nets)
    out: dict[str, dict] = {}
    per_round = max(1, steps // rounds)
    for i, stage in enumerate(built["new"]):
        twins = {path: stages[i] for path, stages in built.items()}
        if stage.steps == 0:
            secs = {}
            for path, s in twins.items():
                t0 = time.perf_counter()
                s.run()
                secs[path] = time.perf_counter() - t0
            out[stage.name] = {"one_shot_s": round(secs["new"], 3)}
            continue
        r: dict = {"planned_steps": stage.steps, "fast": bool(getattr(new_cfg, "fast", False))}
        for path, s in twins.items():
            t0 = time.perf_counter()
            _sync(s.update(s.sample()), device)  # the fast path compiles here
            r[f"{path}_first_step_s"] = round(time.perf_counter() - t0, 2)
            for _ in range(warmup):
                info = s.update(s.sample())
            _sync(info if warmup else {}, device)
        wall = dict.fromkeys(twins, 0.0)
        cpu = dict.fromkeys(twins, 0.0)
        sample = dict.fromkeys(twins, 0.0)
        for _ in range(rounds):
            for path, s in twins.items():
                t0, c0 = time.perf_counter(), time.process_time()
                for _ in range(per_round):
                    ts = time.perf_counter()
                    batch = s.sample()
                    sample[path] += time.perf_counter() - ts
                    info = s.update(batch)
                _sync(info, device)
                wall[path] += time.perf_counter() - t0
                cpu[path] += time.process_time() - c0
        n = per_round * rounds
        for path in twins:
            r[f"{path}_steps_per_s"] = round(n / wall[path], 2)
            # Per second of this process's CPU time: what an otherwise idle machine would give with
            # --threads 1 (the wall-clock figure suffers from other users of the cores).
            r[f"{path}_steps_per_cpu_s"] = round(n / max(cpu[path], 1e-9), 2)
            r[f"{path}_sample_ms"] = round(1000 * sample[path] / n, 3)
        if compare:
            for path in twins:
                if path != "old":
                    suffix = "" if path == "new" else f"_{path}"
                    r[f"ratio{suffix}"] = round(wall["old"] / wall[path], 2)
                    r[f"ratio_cpu{suffix}"] = round(cpu["old"] / max(cpu[path], 1e-9), 2)
        # The first fast step minus an ordinary one: the compile warm-up (inductor's on-disk cache
        # makes repeated runs much shorter than the first one on a machine).
        r["compile_s"] = round(max(0.0, r["new_first_step_s"] - 1.0 / r["new_steps_per_s"]), 2)
        rate = r["new_steps_per_s"]
        r["planned_minutes"] = round((stage.steps / rate + r["compile_s"]) / 60, 1)
        out[stage.name] = r
    return out


def bench_latency(
    method: str, preset: str, env: str, data_obj, repeats: int, overrides: dict | None = None
) -> dict:
    from tdsg_learning import agents
    from tdsg_learning.training import trainer

    agent = agents.agent_module(method)
    cfg = agent.config_for(preset, env, **(overrides or {}))
    short = {f: 5 for f in ("psi_steps", "vae_steps", "rl_steps", "steps") if hasattr(cfg, f)}
    # The update path does not matter for the policy's latency: no compiling for 5 steps.
    cfg = dataclasses.replace(cfg, fast=False, **short)
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        opts = trainer.TrainOptions(log_every=5, checkpoint_every=1000, progress=False, tensorboard=False)
        trainer.train(run, agent, cfg, data_obj, env, preset, options=opts)
        pol = agents.load_policy(run)
        obs = data_obj.observations[0]
        goal = data_obj.observations[-1]
        camera = getattr(pol, "image_shape", None) is not None  # a camera run: the frames too
        one = {"image": data_obj.images[0], "goal_image": data_obj.images[-1]} if camera else {}
        for _ in range(20):
            pol(obs, goal, **one)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            pol(obs, goal, **one)
            ts.append(time.perf_counter() - t0)
        tb = []
        batch_o = data_obj.observations[:64]
        batch_g = data_obj.observations[-64:]
        many = {"image": data_obj.images[:64], "goal_image": data_obj.images[-64:]} if camera else {}
        for _ in range(max(repeats // 10, 10)):
            t0 = time.perf_counter()
            pol(batch_o, batch_g, **many)
            tb.append(time.perf_counter() - t0)
    ts_ms = 1000 * np.asarray(ts)
    return {
        "single_step_ms_median": round(float(np.median(ts_ms)), 3),
        "single_step_ms_p90": round(float(np.percentile(ts_ms, 90)), 3),
        "batch64_ms_median": round(float(1000 * np.median(tb)), 3),
    }


def main() -> int:
    from tdsg_learning.agents import METHODS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--methods", "--method", nargs="+", default=["tdsg"], help=f"'all' or of {METHODS}")
    ap.add_argument("--env", default="pointmaze-medium")
    ap.add_argument("--dataset", help="dataset file (default: collect a small one with the oracle)")
    ap.add_argument("--trajectories", type=int, default=40, help="oracle trajectories when no --dataset")
    ap.add_argument("--traj-steps", type=int, default=1001, help="steps per oracle trajectory")
    ap.add_argument("--steps", type=int, default=100, help="timed updates per gradient stage and path")
    ap.add_argument("--warmup", type=int, default=10, help="untimed updates first (after the compiling one)")
    ap.add_argument("--rounds", type=int, default=5, help="alternating old/new rounds the steps are split in")
    ap.add_argument("--no-compare", action="store_true", help="time only the preset's default path")
    ap.add_argument("--cold-compile", action="store_true", help="bypass inductor's caches (first-run times)")
    ap.add_argument("--no-latency", action="store_true", help="skip the policy latency measurement")
    ap.add_argument("--also-fp32", action="store_true", help="also time the fast path with float32 matmuls")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: best on a shared machine)")
    ap.add_argument("--latency-repeats", type=int, default=2000)
    ap.add_argument("--profile", action="store_true", help="per-step phase profile of every stage and path")
    ap.add_argument("--compare", metavar="TREE", help="this tree against the checkout TREE, per CPU-second")
    ap.add_argument("--out", help="--profile/--compare: write OUT.json (and OUT.md for --profile)")
    ap.add_argument("--encoder", nargs="+", default=None, metavar="KIND",
                    help="image encoders to time (small, impala; needs a --dataset with images)")  # fmt: skip
    args = ap.parse_args()
    methods = list(METHODS) if args.methods == ["all"] else args.methods
    torch.set_num_threads(args.threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.cold_compile:
        from torch._inductor import config as inductor_config

        inductor_config.force_disable_caches = True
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
    if args.profile or args.compare:
        return profile_or_compare(args, methods, data_obj, source)
    results: dict = {}
    variants = [(m, k) for m in methods for k in (args.encoder or [None])]  # k: an image encoder
    for preset in args.presets:
        for method, encoder in variants:
            overrides = {"encoder": encoder} if encoder else {}
            label = f"{method}+{encoder}" if encoder else method
            load_before = load_average()
            stages = bench_stages(
                method,
                preset,
                args.env,
                data_obj,
                args.device,
                args.steps,
                args.warmup,
                args.rounds,
                compare=not args.no_compare,
                also_fp32=args.also_fp32,
                overrides=overrides,
            )
            lat = (
                bench_latency(method, preset, args.env, data_obj, args.latency_repeats, overrides)
                if args.device == "cpu" and not args.no_latency
                else {}
            )
            results.setdefault(preset, {})[label] = {
                "stages": stages,
                "latency": lat,
                "load_before": load_before,
                "load_after": load_average(),
            }
            print(f"\n== {label} preset={preset}  (load avg before {load_before}, after {load_average()})")
            for name, r in stages.items():
                if "new_steps_per_s" not in r:
                    print(f"  {name:14s} one-shot {r['one_shot_s']:.2f} s")
                    continue
                line = f"  {name:14s} "
                if "ratio" in r:
                    line += (
                        f"old {r['old_steps_per_s']:7.1f} steps/s, new {r['new_steps_per_s']:7.1f} steps/s, "
                        f"ratio {r['ratio']:5.2f} (per CPU-s: old {r['old_steps_per_cpu_s']:.1f}, "
                        f"new {r['new_steps_per_cpu_s']:.1f}, ratio {r['ratio_cpu']:.2f}); "
                    )
                else:
                    line += f"{r['new_steps_per_s']:7.1f} steps/s ({r['new_steps_per_cpu_s']:.1f}/CPU-s); "
                if "ratio_fp32" in r:
                    line += f"fast fp32 {r['fp32_steps_per_s']:.1f} steps/s, ratio {r['ratio_fp32']:.2f}; "
                print(
                    line + f"compile {r['compile_s']:.1f} s; sampling {r['new_sample_ms']:.2f} ms/batch; "
                    f"{r['planned_steps']} steps ≈ {r['planned_minutes']} min"
                )
            if lat:
                print(
                    f"  policy latency: single step median {lat['single_step_ms_median']} ms "
                    f"(p90 {lat['single_step_ms_p90']} ms), batch of 64 {lat['batch64_ms_median']} ms"
                )
    print("\n" + json.dumps(results))
    return 0


def profile_or_compare(args: argparse.Namespace, methods: list[str], data_obj, source: str) -> int:
    import platform

    import train_profile as tp

    arrays = {k: getattr(data_obj, k) for k in ("observations", "actions", "terminals")}
    results: dict = {"dataset": source, "torch": torch.__version__, "cpu": platform.processor() or "n/a"}
    for preset in args.presets:
        load0 = tp.load_average()
        print(f"\n== preset {preset} (load average {load0})", flush=True)
        if args.compare:
            with tempfile.TemporaryDirectory() as tmp:
                data_file = Path(tmp) / "data.npz"
                np.savez(data_file, **arrays)
                res = tp.compare(
                    Path(args.compare).resolve(), methods, preset, args.env, data_file,
                    max(1, args.steps // args.rounds), args.warmup, args.rounds, args.device,
                )  # fmt: skip
        else:
            res = tp.profile(methods, preset, args.env, arrays, args.steps, args.warmup, args.device)
        results[preset] = {"load_before": load0, "load_after": tp.load_average(), "stages": res}
        if args.out and args.profile:
            head = (
                f"# Per-step profile, preset {preset}\n\nDataset: {source}; torch {torch.__version__}; "
                f"threads {args.threads}; {args.steps} timed steps per stage and path; load average "
                f"{load0} before, {tp.load_average()} after (2 cores shared with other jobs)."
            )
            suffix = "" if len(args.presets) == 1 else f"-{preset}"
            Path(f"{args.out}{suffix}.md").write_text(tp.profile_markdown(res, head))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(f"{args.out}.json").write_text(json.dumps(results, indent=1) + "\n")
    print("\n" + json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
