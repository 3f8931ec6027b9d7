"""`tdsg collect`: record oracle rollouts in a maze as a rosbag2/MCAP bag."""

from __future__ import annotations

import argparse
import sys

from tdsg_learning.envs.registry import MAP_HELP
from tdsg_ros.cli import errors


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "collect",
        help="record BFS+PD oracle rollouts as a rosbag2 bag (OGBench navigate/stitch recipe)",
        description=(
            "Drive the noisy BFS+PD waypoint oracle through a PointMaze (or, with --expert, the ant's "
            "locomotion expert to BFS waypoints through an AntMaze) and record the sim bridge's "
            "topics (/clock, /tdsg/observation, /odom, /tdsg/command, /goal_pose, /tdsg/episode, and "
            "/joint_states for the ant) "
            "in sim time into a rosbag2 directory (metadata.yaml + zstd MCAP). Defaults follow "
            "OGBench: navigate = 1000 x 1001 steps, stitch = 5000 x 201 steps."
        ),
    )
    p.add_argument("--env", default="pointmaze-medium", help="environment (default: pointmaze-medium)")
    p.add_argument("--map", default=None, help=MAP_HELP)
    p.add_argument("--kind", choices=["navigate", "stitch"], default="navigate", help="dataset recipe")
    p.add_argument(
        "--command",
        choices=["array", "twist"],
        default="array",
        help="array: /tdsg/command (force); twist: /cmd_vel (desired velocity, as a robot base log)",
    )
    p.add_argument("--steps", type=int, default=None, help="total steps (default: the recipe's full size)")
    p.add_argument("--episode-steps", type=int, default=None, help="steps per trajectory (1001 / 201)")
    p.add_argument("--noise", type=float, default=None,
                   help="point: std of the action noise (default 0.5); ant: std of the torque noise as a "
                   "fraction of OGBench's ant torque range, gear 30 (default 0.2 = OGBench's datasets; "
                   "σ = 0.04 on gymnasium's gear-150 actions)")  # fmt: skip
    p.add_argument("--expert", default=None,
                   help="antmaze: the locomotion expert's directory (tdsg expert train), which walks "
                   "the ant to BFS waypoints")  # fmt: skip
    p.add_argument("--camera", action="store_true",
                   help="also record the sim camera: /camera/image_raw (rgb8) and /camera/camera_info")
    p.add_argument("--camera-view", choices=["follow", "overview"], default="follow",
                   help="follow: top-down on the body; overview: the whole maze (with --camera)")
    p.add_argument("--camera-size", type=int, default=64, help="square frame size in pixels (with --camera)")
    p.add_argument("--seed", type=int, default=0, help="seed of the env, start/goal cells and noise")
    p.add_argument("--out", required=True, help="bag directory to create (must not exist)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tdsg_learning.envs import registry
    from tdsg_ros.bag.collect import CollectConfig, collect

    try:
        env = registry.with_map(args.env, args.map)
    except ValueError as exc:
        return errors.fail("tdsg collect", exc)
    cfg = CollectConfig(
        env=env,
        kind=args.kind,
        steps=args.steps,
        episode_steps=args.episode_steps,
        noise=args.noise,
        seed=args.seed,
        command=args.command,
        expert=args.expert,
        camera=args.camera,
        camera_view=args.camera_view,
        camera_size=args.camera_size,
    )
    try:
        errors.check_min(("--seed", args.seed, 0))
        res = collect(cfg, args.out, progress=not args.no_progress)
    except (ValueError, OSError) as exc:  # bad settings, an --out that exists or cannot be created
        return errors.fail("tdsg collect", exc)
    registry.print_map_notes(env, sys.stdout)  # what loading the map changed (walled-off cells, ...)
    note = " (interrupted; the bag is finalized and usable)" if res.interrupted else ""
    if cfg.expert:  # legged bodies: how often the expert fell under this noise (target ≤ 0.2 / 1000)
        note = f", {res.falls} ended early by a fall ({res.falls_per_1000:.2f} per 1000 steps){note}"
    print(
        f"wrote {res.bag}: {res.steps} steps in {res.trajectories} trajectories, {res.messages} messages, "
        f"{res.seconds:.1f} s ({res.steps / max(res.seconds, 1e-9):,.0f} steps/s){note}"
    )
    return 130 if res.interrupted else 0
