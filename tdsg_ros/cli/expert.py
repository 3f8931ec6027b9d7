"""`tdsg expert train` and `tdsg expert eval`: the AntMaze locomotion expert (SAC, online in MuJoCo)."""

from __future__ import annotations

import argparse

from tdsg_ros.cli import errors
from tdsg_ros.cli.train import parse_override


def parse_arena(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expects KEY=VALUE, got {text!r}")
    return parse_override(text)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("expert", help="train / evaluate the ant's goal-direction locomotion expert")
    sub = p.add_subparsers(dest="expert_command", metavar="{train,eval}")
    sub.required = True

    pt = sub.add_parser(
        "train",
        help="train the expert with SAC in an open MuJoCo arena",
        description=(
            "Train a goal-direction controller for the AntMaze ant with SAC (online, MuJoCo): input the "
            "ant's proprioceptive state and a commanded direction, output the 8 torques. Reward = velocity "
            "along the direction (a new random direction every 20-100 steps) + alive bonus - control cost. "
            "Writes OUT/config.json, OUT/weights.safetensors, OUT/status.json, OUT/metrics.csv, OUT/tb and "
            "OUT/checkpoints/latest.pt; --resume continues a run to the same weights an uninterrupted run "
            "of the same --steps gives."
        ),
    )
    pt.add_argument("--env", required=True, help="an ant env (antmaze-medium, antmaze-large, antmaze@MAP)")
    pt.add_argument("--out", required=True, help="expert directory to create (or continue with --resume)")
    pt.add_argument("--steps", type=int, default=None, help="env steps of the whole run (default 400000)")
    pt.add_argument(
        "--minutes", type=float, default=None, help="time budget of this call; stops cleanly, resumable"
    )
    pt.add_argument(
        "--clock", choices=("cpu", "wall"), default="cpu", help="what --minutes counts (default cpu)"
    )
    pt.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/latest.pt")
    pt.add_argument("--init-from", default=None, metavar="EXPERT",
                    help="start a new run in OUT from EXPERT's weights and step count, an empty "
                    "replay buffer (resumes a run whose checkpoint is gone; not bit-exact)")  # fmt: skip
    pt.add_argument("--arena", action="append", default=[], type=parse_arena, metavar="KEY=VALUE",
                    help="set an arena field for a new or warm-started run (repeatable; e.g. "
                    "torque_noise=0.5: torque noise in --noise units of `tdsg collect`, "
                    "healthy_reward=2.0); fields: tdsg_learning/expert/arena.py ArenaConfig")  # fmt: skip
    pt.add_argument("--sac", action="append", default=[], type=parse_arena, metavar="KEY=VALUE",
                    help="set a SACConfig field for a new or warm-started run (repeatable; e.g. "
                    "actor_lr=1e-4; a warm start keeps the network shapes)")  # fmt: skip
    pt.add_argument("--update-after", type=int, default=None,
                    help="env steps in the buffer before updates start (default 5000; a warm start "
                    "acts with the source's policy until then)")  # fmt: skip
    pt.add_argument("--device", default="cpu", help="cpu or cuda (the networks and updates)")
    pt.add_argument("--seed", type=int, default=None, help="seed (default 0; a resume keeps the run's)")
    pt.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (default 1: fastest when shared)"
    )
    pt.add_argument("--no-progress", action="store_true", help="no progress bar")
    pt.set_defaults(func=run_train)

    pe = sub.add_parser(
        "eval",
        help="speed toward commanded directions and one-cell waypoint success in a maze",
        description=(
            "Deterministic expert: mean speed along commanded directions in the open arena (m/s, and the "
            "fraction of the distance walked that went the commanded way), and the success at reaching the "
            "centre of an adjacent free cell (within 0.5 cell in 200 steps) from random free cells of --env. "
            "Writes EXPERT/eval.json (or --out)."
        ),
    )
    pe.add_argument("--expert", required=True, help="expert directory (from `tdsg expert train`)")
    pe.add_argument("--env", required=True, help="the maze of the waypoint test, e.g. antmaze-medium")
    pe.add_argument("--episodes", type=int, default=50, help="waypoint episodes (default 50)")
    pe.add_argument(
        "--speed-episodes", type=int, default=None, help="500-step arena episodes (default episodes/5)"
    )
    pe.add_argument(
        "--suite-episodes",
        type=int,
        default=2,
        help="episodes per suite task, the expert driven by BFS waypoints (default 2; 0: skip)",
    )
    pe.add_argument(
        "--fall-steps", type=int, default=0,
        help="steps of the collector's driving (BFS waypoints, torque noise, a new goal on each success) "
        "to count falls per 1000 steps by rule, and how many the ant recovers from (default 0: skip)",
    )  # fmt: skip
    pe.add_argument("--noise", type=float, default=None,
                    help="torque noise of --fall-steps, in `tdsg collect --noise` units (0.2)")  # fmt: skip
    pe.add_argument("--seed", type=int, default=0, help="seed of cells, directions and resets")
    pe.add_argument("--out", default=None, help="report file (default EXPERT/eval.json)")
    pe.set_defaults(func=run_eval)


def run_train(args: argparse.Namespace) -> int:
    from pathlib import Path

    import torch

    from tdsg_learning.expert import train as T

    prog = "tdsg expert train"
    try:
        errors.check_min(("--steps", args.steps, 1), ("--threads", args.threads, 1), ("--seed", args.seed, 0),
                         ("--update-after", args.update_after, 1))  # fmt: skip
        T.check_env(args.env)
        if args.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"--device {args.device}: no CUDA device available to torch")
        budget = T.Budget(args.minutes, args.clock) if args.minutes is not None else None
        out = Path(args.out)
        T.check_out_dir(out, args.resume)
        torch.set_num_threads(args.threads)
        tc = T.TrainConfig()
        if args.steps is not None:
            tc.steps = args.steps
        if args.update_after is not None:
            if args.resume and (out / T.CHECKPOINT).exists():
                raise ValueError("--update-after: a run's settings are fixed when it starts; "
                                 "--resume continues as is")  # fmt: skip
            tc.update_after = args.update_after
        if args.seed is not None:
            tc.seed = args.seed
        elif args.resume and T.is_expert_dir(out):
            tc.seed = int(T.rundir.read_json(out / T.rundir.CONFIG)["train"]["seed"])
        T.train(out, args.env, tc, device=args.device, resume=args.resume, budget=budget,
                progress=not args.no_progress, init_from=args.init_from,
                arena_changes=dict(args.arena), sac_changes=dict(args.sac))  # fmt: skip
        status = T.rundir.read_json(out / T.STATUS)
    except (ValueError, KeyError, OSError) as exc:
        return errors.fail(prog, exc)
    call = status["calls"][-1]
    why = {"budget": "at the --minutes budget"}.get(call["stopped"], f"by {call['stopped']}")
    state = "finished" if status["finished"] else f"stopped {why}; continue with --resume"
    print(
        f"expert: {out} ({status['steps_done']} / {status['steps_target']} steps, {state}; "
        f"{call['steps_per_s']} steps/s this call)"
    )
    return 130 if call["stopped"] == "SIGINT" else 0


def run_eval(args: argparse.Namespace) -> int:
    import math
    from pathlib import Path

    from tdsg_learning.expert import evaluate as E
    from tdsg_learning.expert import train as T

    prog = "tdsg expert eval"
    try:
        errors.check_min(
            ("--episodes", args.episodes, 1),
            ("--speed-episodes", args.speed_episodes, 1),
            ("--suite-episodes", args.suite_episodes, 0),
            ("--seed", args.seed, 0),
            ("--fall-steps", args.fall_steps, 0),
        )
        T.check_env(args.env)
        if args.noise is not None and not (math.isfinite(args.noise) and args.noise >= 0):
            raise ValueError(f"--noise {args.noise}: must be a finite value >= 0")
        try:
            expert = E.Expert(args.expert)
        except (ValueError, OSError) as exc:
            raise ValueError(f"--expert {errors.message(exc)}") from None
        report = E.evaluate(expert, args.env, args.episodes, args.speed_episodes, args.suite_episodes,
                            args.seed, args.out, args.fall_steps, args.noise)  # fmt: skip
    except (ValueError, KeyError, OSError) as exc:
        return errors.fail(prog, exc)
    s, w = report["speed"], report["waypoints"]
    print(
        f"speed toward commanded directions: {s['speed_along']:.2f} m/s "
        f"({100 * s['alignment']:.0f}% of the distance walked along the command; "
        f"{s['speed']:.2f} m/s overall, {s['fall_rate']:.2f} falls/episode)"
    )
    print(
        f"one-cell waypoints in {args.env}: {100 * w['success']:.0f}% of {w['episodes']} "
        f"(95% CI {100 * w['ci95'][0]:.0f}-{100 * w['ci95'][1]:.0f}%) within {w['radius_m']:.1f} m "
        f"in {w['max_steps']} steps"
    )
    if "suite" in report:
        u = report["suite"]
        tasks = ", ".join(f"{k}: {100 * v:.0f}%" for k, v in u["per_task"].items())
        print(
            f"suite of {args.env}, BFS waypoints driving the expert: {100 * u['success']:.0f}% of "
            f"{u['episodes']} (95% CI {100 * u['ci95'][0]:.0f}-{100 * u['ci95'][1]:.0f}%; per task {tasks})"
        )
    if "falls" in report:
        f = report["falls"]
        rules = ", ".join(f"{k} {n} ({f['recovered'][k]} recovered)" for k, n in f["by_rule"].items())
        print(
            f"falls in {f['steps']} steps of collection driving at noise {f['noise']:g}: "
            f"{f['falls_per_1000_steps']:.2f} per 1000 steps ({rules}); the torso rose above 1 m "
            f"{f['hops']} times, {f['hops_then_fell']} of them followed by a fall"
        )
    print(f"report: {Path(args.out) if args.out else Path(args.expert) / E.EVAL}")
    return 0
