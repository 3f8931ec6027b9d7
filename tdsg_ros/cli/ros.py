"""`tdsg ros up` and `tdsg ros eval`: the deployed nodes without `launch`."""

from __future__ import annotations

import argparse
import sys

from tdsg_ros.cli import errors
from tdsg_ros.cli.train import add_set_argument

SEPARATE_HELP = "planner and controller as two processes (default: composed in one agent process)"
MANAGED_HELP = (
    "planner and controller as lifecycle nodes (the managed_agent process), configured and activated "
    "through their change_state services as a lifecycle manager does"
)
SET_HELP = (
    "change a deployment setting of the run (JSON value), as `tdsg eval --set`, e.g. --set "
    "direct_goal=false (TDSG): the planner's and controller's deploy.KEY parameter{}"
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "ros",
        help="run the ROS 2 nodes: bring up the graph, or evaluate a run closed-loop over DDS",
        description="Start the sim bridge, planner, controller (and recorder) without ros2 launch.",
    )
    sub = p.add_subparsers(dest="ros_command", metavar="ACTION")

    up = sub.add_parser(
        "up",
        help="start all nodes until Ctrl-C",
        description="Start sim_bridge, planner, controller (and recorder with --record) as "
        "processes, the planner and controller composed in one `agent` process (--separate: a "
        "process each; --in-process: all nodes in one); Ctrl-C stops them all.",
    )
    up.add_argument("--run", required=True, help="run directory (runs/NAME) from `tdsg train`")
    up.add_argument("--env", default=None, help="maze env for the sim bridge (default: the run's env)")
    up.add_argument("--record", default=None, help="record into this new bag directory")
    up.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="sim bridge mode (lockstep: one step per command; realtime: fixed-rate timer)",
    )
    up.add_argument("--task", type=int, default=1, help="first episode: task 1..5, 0 = random (1)")
    up.add_argument("--seed", type=int, default=0, help="reset seed of the first episode (0)")
    up.add_argument(
        "--params-file", default=None, help="ROS params YAML passed to every node (config/tdsg.yaml)"
    )
    up.add_argument("--in-process", action="store_true", help="all nodes in one process and one executor")
    up.add_argument("--separate", action="store_true", help=SEPARATE_HELP)
    up.add_argument(
        "--namespace", default="/", help="namespace of every node, e.g. /robot1 (/clock stays global)"
    )
    up.add_argument("--managed", action="store_true", help=MANAGED_HELP)
    add_set_argument(up, SET_HELP.format(""))
    up.set_defaults(func=_up)

    ev = sub.add_parser(
        "eval",
        help="closed-loop evaluation over DDS (the 5 tasks, K episodes each)",
        description="Evaluate RUN through the deployed nodes (lockstep, the sim bridge and the "
        "composed planner + controller as processes), recording every episode; writes "
        "RUN/eval-ros.json.",
    )
    ev.add_argument("--run", required=True, help="run directory (runs/NAME) from `tdsg train`")
    ev.add_argument("--env", default=None, help="env name (default: the run's env)")
    ev.add_argument("--episodes", type=int, default=10, help="episodes per task (10)")
    ev.add_argument("--seed", type=int, default=0, help="reset-noise seed, as in `tdsg eval --seed` (0)")
    ev.add_argument("--max-steps", type=int, default=None, help="step limit (default: 2000 giant, 1000 else)")
    ev.add_argument("--record", default=None, help="bag directory (default: RUN/ros-eval-bag; '' = none)")
    ev.add_argument("--out", default=None, help="JSON path (default: RUN/eval-ros.json)")
    ev.add_argument("--namespace", default="/", help="namespace of the evaluated nodes, e.g. /robot1")
    ev.add_argument("--separate", action="store_true", help=SEPARATE_HELP)
    ev.add_argument("--managed", action="store_true", help=MANAGED_HELP)
    add_set_argument(ev, SET_HELP.format("; written into the JSON's 'deploy'"))
    ev.set_defaults(func=_eval)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _env_of(run: str, env: str | None) -> str:
    """The env to run: --env, else the run's (its config.json checked); ValueError/OSError naming it."""
    from tdsg_ros.system import preflight

    return preflight.resolve_env(run, env)


def _up(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tdsg_ros.system import bringup, preflight

    try:
        env = _env_of(args.run, args.env)
        # Everything a node would refuse after the others started, refused before any starts.
        preflight.check_weights(args.run)
        if args.record and Path(args.record).exists():
            raise FileExistsError(f"--record {args.record}: exists (a bag is never overwritten)")
        if not 0 <= args.task <= 5:
            raise ValueError(f"--task {args.task}: expected 0 (random start and goal) or a task 1..5")
        errors.check_min(("--seed", args.seed, 0))
        if sum((args.in_process, args.separate, args.managed)) > 1:
            raise ValueError("--in-process, --separate and --managed exclude each other")
        preflight.check_deploy(args.run, dict(args.overrides))
    except (ValueError, OSError) as exc:
        return errors.fail("tdsg ros up", exc)
    cfg = bringup.BringupConfig.for_run(
        run=args.run,
        env=env,
        mode=args.mode,
        seed=args.seed,
        task_id=args.task,
        record=args.record,
        params_file=args.params_file,
        namespace=args.namespace,
        compose=not args.separate,
        deploy=dict(args.overrides),
        managed=args.managed,
    )
    return bringup.up(cfg, in_process=args.in_process)


def _eval(args: argparse.Namespace) -> int:
    from tdsg_ros.system import preflight, ros_eval

    try:
        env = _env_of(args.run, args.env)
        errors.check_min(
            ("--episodes", args.episodes, 1), ("--max-steps", args.max_steps, 1), ("--seed", args.seed, 0)
        )
        preflight.check_deploy(args.run, dict(args.overrides))
        if args.managed and args.separate:
            raise ValueError("--separate and --managed exclude each other")
    except (ValueError, OSError) as exc:
        return errors.fail("tdsg ros eval", exc)
    cfg = ros_eval.RosEvalConfig(
        run=args.run,
        env=env,
        episodes=args.episodes,
        seed=args.seed,
        max_steps=args.max_steps,
        record=args.record,
        out=args.out,
        namespace=args.namespace,
        compose=not args.separate,
        deploy=dict(args.overrides),
        managed=args.managed,
    )
    try:
        s = ros_eval.evaluate(cfg)
    except (FileExistsError, ValueError) as exc:  # bad input: the --record bag exists, a bad run
        return errors.fail("tdsg ros eval", exc)
    except (RuntimeError, TimeoutError) as exc:  # the graph did not come up or answer in time
        print(f"tdsg ros eval: error: {errors.one_line(exc)}", file=sys.stderr)
        return 1
    o = s["overall"]
    print(
        f"success {o['success_rate']:.3f} (95% CI {o['ci95'][0]:.3f}-{o['ci95'][1]:.3f}) over "
        f"{o['episodes']} episodes; {s['steps_per_s']:.0f} steps/s over DDS"
    )
    for t, r in s["per_task"].items():
        print(f"  task {t}: {r['success_rate']:.2f} ({r['episodes']} episodes)")
    print(f"results written to {s['out']}" + (f"; bag written to {s['bag']}" if s["bag"] else ""))
    return 0
