"""`tdsg eval RUN`: success rate of a trained run on the env's 5-task suite or on random pairs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tdsg_learning.envs.registry import MAP_HELP, label
from tdsg_ros.cli import errors
from tdsg_ros.cli.train import add_set_argument


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval",
        help="evaluate a trained run (success with 95%% intervals, eval.json, videos, Figure-4 plot)",
        description=(
            "Roll out the run's deterministic policy on a maze. --tasks suite: the env's 5 tasks "
            "(OGBench's), --episodes episodes each; --tasks random / far: --episodes held-out "
            "(start, goal) cell pairs at least 6 / 15 BFS cells apart (--min-bfs), one episode each. "
            "Writes eval.json (suite) or eval-random.json / eval-far.json into the run directory "
            "(eval-ENV.json / eval-ENV-random.json for an env other than the run's own), one "
            "GIF per task under videos/ and a Figure-4-style plot under figures/."
        ),
    )
    p.add_argument("run", help="run directory (runs/NAME) written by `tdsg train`")
    p.add_argument("--env", default=None, help="env name, e.g. pointmaze-large (default: the run's env)")
    p.add_argument("--map", default=None, help=MAP_HELP)
    p.add_argument("--episodes", type=int, default=50, help="suite: episodes per task; random: pairs (50)")
    p.add_argument("--workers", type=int, default=2, help="worker processes for the episodes (2)")
    p.add_argument("--tasks", choices=("suite", "random", "far"), default="suite", help="task set (suite)")
    p.add_argument(
        "--min-bfs", type=int, default=None, help="random/far: minimum BFS cell distance of a pair (6 / 15)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random pairs and the reset noise (0)")
    p.add_argument("--max-steps", type=int, default=None, help="step limit (default: 2000 giant, 1000 else)")
    p.add_argument("--out", default=None, help="JSON path (default: RUN/eval.json or RUN/eval-random.json)")
    p.add_argument("--no-render", action="store_true", help="skip the per-task GIFs")
    p.add_argument("--no-figure", action="store_true", help="skip the Figure-4-style plot")
    p.add_argument("--camera-frames", type=int, default=None, metavar="N",
                   help="a PNG strip of N sim camera frames along each GIF's rollout, and the goal's "
                   "frame (default: 6 on a camera env, none on a state env; 0: none)")  # fmt: skip
    p.add_argument("--device", default="cpu", help="torch device for the policy (cpu)")
    p.add_argument(
        "--oracle",
        action="store_true",
        help="evaluate the noise-free BFS+PD waypoint controller instead (a reference upper bound; "
        "RUN is then only the output directory; point mazes)",
    )
    add_set_argument(
        p,
        "change a deployment setting of the run (JSON value), e.g. --set direct_goal=false "
        "(TDSG); written into the eval JSON's 'deploy'",
    )
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    import functools
    import os

    from tdsg_learning.training import env_check, rundir

    os.environ.setdefault("MUJOCO_GL", "egl")
    from tdsg_learning.evaluation import evaluate, oracle_policy, rollouts

    run = Path(args.run)
    from tdsg_learning.envs import map_runs, registry

    deploy = dict(args.overrides)
    if deploy and args.oracle:
        return errors.fail("tdsg eval", "--set applies to a trained run, not --oracle")

    try:
        errors.check_min(("--episodes", args.episodes, 1), ("--workers", args.workers, 1),
                         ("--max-steps", args.max_steps, 1), ("--seed", args.seed, 0),
                         ("--min-bfs", args.min_bfs, 1),
                         ("--camera-frames", args.camera_frames, 0))  # fmt: skip
        if args.min_bfs is not None and args.tasks == "suite":
            return errors.fail("tdsg eval", "--min-bfs applies to --tasks random|far")
        if args.oracle:
            if not (args.env or args.map):
                return errors.fail("tdsg eval", "--oracle needs --env")
            env_name = registry.with_map(args.env or "pointmaze", args.map)
            factory = functools.partial(oracle_policy.OraclePolicy, env_name)
        else:
            trained = rundir.read_record(run)["env"]
            factory = functools.partial(rollouts.load_policy, str(run), args.device, deploy)
            given = args.env or args.map
            env_name = registry.with_map(args.env or trained, args.map) if given else trained
            # The run's own copy of its map; another maze is refused, naming both.
            env_name = map_runs.env_for_run(run, env_name) if env_name == trained else env_name
            map_runs.check_run_env(run, trained, env_name)
        env_check.check_env(env_name)
        import torch

        torch.set_num_threads(int(os.environ.get("TDSG_NUM_THREADS", "1")))
        factory()  # load once here: a bad run fails with one line, not once per worker process
        report = evaluate.evaluate(
            run,
            env_name,
            task_set=args.tasks,
            episodes=args.episodes,
            workers=args.workers,
            seed=args.seed,
            render=not args.no_render,
            figure=not args.no_figure,
            policy_factory=factory,
            out=args.out,
            max_steps=args.max_steps,
            min_bfs=args.min_bfs,
            deploy=deploy,
            camera_frames=args.camera_frames,
        )
    except (ValueError, KeyError, OSError) as e:
        return errors.fail("tdsg eval", e)
    registry.print_map_notes(env_name, sys.stdout)  # what loading the map changed (walled-off cells)
    lo, hi = report["ci95"]
    for tid, t in report["per_task"].items():
        if args.tasks == "suite":
            print(
                f"task {tid} {tuple(t['start_cell'])}->{tuple(t['goal_cell'])}: "
                f"{100 * t['success']:.0f}% ({t['successes']}/{t['episodes']})"
            )
    print(
        f"{label(env_name)} {args.tasks}: success {100 * report['success']:.1f}% "
        f"[95% CI {100 * lo:.1f}-{100 * hi:.1f}] over {report['episodes']} episodes "
        f"in {report['wall_s']:.0f} s"
    )
    print(f"wrote {report['path']}" + (f", figure {report['figure']}" if report.get("figure") else ""))
    return 0
