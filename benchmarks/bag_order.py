"""Is a recorded lockstep loop's bag in causal order? Mispaired observations, per recorder stamp source.

Runs `tdsg ros eval` with a recording (the sim bridge, the agent or the two separate nodes, and
the recorder as processes), then reads the bag in file order and counts where two observations
or two commands follow each other on /tdsg/observation + /tdsg/command: in a lockstep loop they
alternate, and each such repeat is a row the converter pairs with the wrong command. Also
converts the bag and checks every episode has steps + 1 rows.

    python benchmarks/bag_order.py [--run RUN] [--stamp-source source reception] [--separate]

RUN: any trained run (a `tdsg train` output); without it a tiny TDSG run is trained first
(`ros_loop.tiny_run`, ~10 s). Each stamp source is one evaluation of 5 tasks x `--episodes`
episodes of `--max-steps` steps.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path


def check(run: Path, stamp_source: str, episodes: int, max_steps: int, separate: bool, tmp: Path) -> str:
    from tdsg_learning.data.dataset import load, trajectory_bounds
    from tdsg_ros import topics as T
    from tdsg_ros.bag.convert import convert
    from tdsg_ros.bag.fields import DEFAULT_MAP
    from tdsg_ros.bag.read import McapScanner
    from tdsg_ros.system import ros_eval

    bag = tmp / "bag"
    summary = ros_eval.evaluate(ros_eval.RosEvalConfig(
        run=str(run), episodes=episodes, max_steps=max_steps, record=str(bag), out=str(tmp / "eval.json"),
        log_dir=str(tmp / "logs"), progress=False, compose=not separate,
        node_params={"recorder": {"stamp_source": stamp_source}}))  # fmt: skip
    scanner = McapScanner(sorted(bag.glob("*.mcap")))
    loop = {T.OBSERVATION.name: "O", T.COMMAND.name: "C"}
    order, stamps = [], []
    for batch in scanner.batches():
        for t_ns, cid, _ in batch:
            stamps.append(t_ns)
            kind = loop.get(scanner.channels[cid].topic)
            if kind:
                order.append(kind)
    repeats = sum(a == b for a, b in zip(order, order[1:], strict=False))
    report = convert(bag, tmp / "data.npz", topic_map=dict(DEFAULT_MAP, staleness=5.0, gap=10.0))
    starts, ends = trajectory_bounds(load(tmp / "data.npz").terminals)
    rows = [int(e - s + 1) for s, e in zip(starts, ends, strict=True)]
    want = [e["steps"] + 1 for e in summary["episodes"]]
    wrong = sum(r != w for r, w in zip(rows, want, strict=False)) + abs(len(rows) - len(want))
    monotone = all(a <= b for a, b in zip(stamps, stamps[1:], strict=False))
    return (
        f"stamp_source {stamp_source}: {repeats} of {len(order)} loop messages follow one of their own "
        f"kind ({100 * repeats / max(len(order), 1):.1f}%: a swapped observation/command pair makes "
        f"two, so this is also the share of mispaired rows); file order is stamp order: {monotone}; "
        f"episodes with the wrong "
        f"row count: {wrong} of {len(want)}; dropped rows: {sum(report.dropped.values())}; "
        f"{summary['steps_per_s']:.0f} steps/s recorded"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", default=None, help="run directory to evaluate (default: train a tiny one)")
    parser.add_argument("--stamp-source", nargs="+", default=["source", "reception"],
                        help="recorder stamp sources, one evaluation each (source reception)")  # fmt: skip
    parser.add_argument("--episodes", type=int, default=4, help="episodes per task (4: 20 episodes)")
    parser.add_argument("--max-steps", type=int, default=100, help="step limit per episode (100)")
    parser.add_argument("--separate", action="store_true", help="planner and controller as two processes")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    with tempfile.TemporaryDirectory() as tmp:
        if args.run:
            run = Path(args.run)
        else:
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            from ros_loop import tiny_run

            run = tiny_run(Path(tmp) / "tiny", "pointmaze-medium")
        for k, source in enumerate(args.stamp_source):
            (Path(tmp) / f"eval{k}").mkdir()
            print(check(run, source, args.episodes, args.max_steps, args.separate, Path(tmp) / f"eval{k}"),
                  flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
