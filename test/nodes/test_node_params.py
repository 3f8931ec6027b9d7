"""Bad startup parameters of every node (issue 13): exit 2 with one line naming the parameter.

Each case starts the real node executable (`python -m tdsg_ros.nodes.<node> --ros-args -p ...`)
and checks the exit code, that the output is that one line (no traceback, no node running
on a wrong value) and, for the recorder, that no bag was created. `sim_bridge -p task_id:=99`
used to run a random task and `-p max_steps:=abc` printed rclpy's traceback.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from ros_harness import start_node

pytestmark = pytest.mark.ros

ENV = "pointmaze-medium"
BRIDGE = "sim_bridge"
SUITE = r"\[1, 2, 3, 4, 5\]"

CASES = [
    (BRIDGE, {"env": ENV, "max_steps": "abc"}, r"sim_bridge: parameter 'max_steps': expected an integer"),
    (BRIDGE, {"env": ENV, "max_steps": -5}, r"parameter 'max_steps' = -5: must be >= 0"),
    (BRIDGE, {"env": ENV, "task_id": 99}, rf"parameter 'task_id' = 99: must be 0 .* {ENV}: {SUITE}"),
    (BRIDGE, {"env": ENV, "task_id": -1}, r"parameter 'task_id' = -1: must be 0"),
    (BRIDGE, {"env": ENV, "task_id": "two"}, r"parameter 'task_id': expected an integer"),
    (BRIDGE, {"env": ENV, "seed": -3}, r"parameter 'seed' = -3: must be >= 0"),
    (BRIDGE, {"env": ENV, "rate_hz": -1.0}, r"parameter 'rate_hz' = -1.0: must be a finite rate >= 0"),
    (BRIDGE, {"env": ENV, "rate_hz": 50}, r"parameter 'rate_hz': expected a number with a decimal point"),
    (BRIDGE, {"env": ENV, "command_timeout": 0.0}, r"parameter 'command_timeout' = 0.0: must be a finite"),
    (BRIDGE, {"env": ENV, "mode": 3}, r"parameter 'mode': expected a string"),
    ("planner", {"marker_every": -1}, r"planner: parameter 'marker_every' = -1: must be >= 0"),
    ("planner", {"markers": "maybe"}, r"planner: parameter 'markers': expected true or false"),
    ("controller", {"subgoal_timeout": 0.0}, r"controller: parameter 'subgoal_timeout' = 0.0: must be"),
    ("controller", {"subgoal_timeout": "abc"}, r"controller: parameter 'subgoal_timeout': expected a number"),
    ("controller", {"sync": "often"}, r"controller: parameter 'sync': expected true or false"),
    ("recorder", {"depth": "abc"}, r"recorder: parameter 'depth': expected an integer"),
    ("recorder", {"depth": 0}, r"recorder: parameter 'depth' = 0: must be >= 1"),
    ("recorder", {"flush_period": "x"}, r"recorder: parameter 'flush_period': expected a number"),
]


IDS = [f"{n}-{'-'.join(f'{k}={v}' for k, v in p.items())}" for n, p, _ in CASES]


@pytest.mark.parametrize("node, params, pattern", CASES, ids=IDS)
def test_bad_startup_parameter_exits_2_with_one_line(node: str, params: dict, pattern: str, tmp_path: Path):
    bag = tmp_path / "bag"
    if node == "recorder":
        params = {"output": str(bag), **params}
    proc = start_node(node, params)
    out, _ = proc.communicate(timeout=90)
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert proc.returncode == 2, out
    assert "Traceback" not in out and len(lines) == 1, out
    assert re.search(pattern, lines[0]), (pattern, lines[0])
    assert not bag.exists()
