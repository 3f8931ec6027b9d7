"""`tdsg bag info` and `tdsg bag convert`."""

from __future__ import annotations

import argparse

from tdsg_ros.cli import errors


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("bag", help="inspect a bag or convert it into a dataset .npz")
    sub = p.add_subparsers(dest="bag_command", metavar="{info,convert}")
    sub.required = True

    pi = sub.add_parser(
        "info",
        help="topics, types, message counts, rates and duration of a bag",
        description=(
            "Summarize a rosbag2 directory or a bare .mcap (also one without metadata.yaml or footer)."
        ),
    )
    pi.add_argument("bag", help="bag directory or .mcap file")
    pi.add_argument("--no-progress", action="store_true", help="no progress bar")
    pi.add_argument(
        "--strict", action="store_true", help="exit 2 on a truncated bag or a corrupt chunk (CRC, zstd)"
    )
    pi.set_defaults(func=run_info)

    pc = sub.add_parser(
        "convert",
        help="bag -> OGBench-layout dataset .npz",
        description=(
            "Build observations from one or more topics/fields, pair each with the command that followed "
            "it, split trajectories on the episode topic or time gaps, and write an .npz with "
            "observations/actions/terminals and the metadata. With no --map it reads our own bags "
            "(/tdsg/observation, /tdsg/command, /tdsg/episode). The map format is documented in "
            "tdsg_ros/bag/convert.py."
        ),
    )
    pc.add_argument("bag", help="bag directory or .mcap file")
    pc.add_argument("--out", required=True, help="output .npz (written atomically)")
    pc.add_argument("--map", default=None, help="topic map YAML (default: our own bags' topics)")
    pc.add_argument(
        "--namespace", default=None,
        help="without --map: the namespace the loop was recorded under, e.g. /robot1 (default: the "
        "bag's own, found from its topics; needed when the bag holds several robots' loops)",
    )  # fmt: skip
    pc.add_argument("--camera", action="store_true",
                    help="without --map: also the sim camera's frames (camera/image_raw) as the dataset's "
                    "images, for a `tdsg collect --camera` bag or a camera run's `tdsg ros eval` bag")
    pc.add_argument("--env", default=None, help="environment name to record in the metadata (a bag that "
                    "records another env is refused unless --force-env)")
    pc.add_argument("--force-env", action="store_true",
                    help="record --env even where it contradicts the env the bag records")
    pc.add_argument("--staleness", type=float, default=None, help="override the map's staleness (s)")
    pc.add_argument("--gap", type=float, default=None, help="override the map's trajectory gap (s)")
    pc.add_argument(
        "--strict",
        action="store_true",
        help="fail on a truncated bag or a corrupt chunk instead of reading up to it / skipping it",
    )
    pc.add_argument("--no-progress", action="store_true", help="no progress bar")
    pc.set_defaults(func=run_convert)


def run_info(args: argparse.Namespace) -> int:
    from tdsg_ros.bag.info import info
    from tdsg_ros.bag.read import BagError

    try:
        result = info(args.bag, progress=not args.no_progress, strict=args.strict)
    except (BagError, OSError) as exc:
        return errors.fail("tdsg bag info", exc)
    print("\n".join(result.lines()))
    return 0


def run_convert(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from tdsg_ros.bag.convert import ConvertError, convert, load_map, product_map

    try:
        if args.env is not None:
            from tdsg_learning.envs.registry import parse_name

            try:
                parse_name(args.env)
            except ValueError as exc:
                raise ConvertError(f"--env: {exc}") from None
        if args.map and (args.namespace is not None or args.camera):
            flag = "--namespace" if args.namespace is not None else "--camera"
            raise ConvertError(f"{flag} applies to the default topic map; a --map names its own topics")
        # The default map under the bag's own namespace: a product bag recorded under /robot1 holds
        # /robot1/tdsg/observation, which the root map would report as missing.
        tm = load_map(args.map) if args.map else product_map(args.bag, args.namespace, args.camera)
        if args.staleness is not None:
            if not 0 <= args.staleness < float("inf"):
                raise ConvertError(f"--staleness {args.staleness}: must be a finite number >= 0 (seconds)")
            tm = replace(tm, staleness=args.staleness)
        if args.gap is not None:
            if not 0 < args.gap < float("inf"):
                raise ConvertError(f"--gap {args.gap}: must be a finite number > 0 (seconds)")
            tm = replace(tm, gap=args.gap)
        report = convert(
            args.bag, args.out, tm, env=args.env, strict=args.strict, progress=not args.no_progress,
            force_env=args.force_env,
        )
    except (ConvertError, OSError) as exc:  # OSError: an --out that cannot be written
        return errors.fail("tdsg bag convert", exc)
    print("\n".join(report.lines()))
    print(f"wrote {report.out}")
    return 0
