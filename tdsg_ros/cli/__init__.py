"""The `tdsg` command line: one entry point, one module per subcommand.

Each module in `SUBCOMMANDS` defines `register(subparsers)`, which adds its
parser and sets `func` (called with the parsed args, returns an exit code).
Subcommand modules import their heavy dependencies (torch, rclpy, mujoco)
inside `func`, so `tdsg --help` stays fast and works without ROS.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import NoReturn

# Order is the order shown by `tdsg --help`.
SUBCOMMANDS: list[str] = ["collect", "bag", "train", "eval", "diagnose", "bench", "demo", "ros", "expert"]


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors on one line, like every other `tdsg` error (subparsers inherit it)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="tdsg",
        description="Train and run TDSG hierarchical goal-reaching policies from rosbag2/MCAP logs.",
    )
    parser.add_argument(
        "--debug", action="store_true", help="show the full traceback of an error (also after the command)"
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(f"tdsg_ros.cli.{name}").register(subparsers)
    return parser


def _prog(args: argparse.Namespace) -> str:
    words = [getattr(args, k, None) for k in ("command", "bag_command", "ros_command", "expert_command")]
    return " ".join(["tdsg", *[w for w in words if w]])


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # --debug anywhere on the line (`tdsg train ... --debug` as well as `tdsg --debug train ...`).
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    from tdsg_ros.cli import errors

    errors.DEBUG = debug
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # the one top-level handler: one line, the traceback only with --debug
        if debug:
            raise
        return errors.unexpected(_prog(args), exc)


if __name__ == "__main__":
    sys.exit(main())
