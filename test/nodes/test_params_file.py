"""config/tdsg.yaml given after `-p` keeps what `-p` set: rcl applies parameter sources in order, so
a `run: ""` in the file blanked `-p run:=RUN` given before it."""

from __future__ import annotations

import pytest
import rclpy
import yaml
from rclpy.context import Context
from rclpy.node import Node
from ros_harness import REPO

PARAMS = REPO / "config" / "tdsg.yaml"
# Parameters with no default (required) or a derived one (empty = derive), per node.
GIVEN = {
    "planner": {"run": "/runs/a", "env": "pointmaze-large", "frame_prefix": "r1/", "frame_id": "world"},
    "controller": {"run": "/runs/a"},
    "recorder": {"output": "/bags/b"},
    "sim_bridge": {"map": "/maps/m.yaml", "frame_prefix": "r1/"},
}


def test_no_section_blanks_a_parameter():
    sections = yaml.safe_load(PARAMS.read_text())
    for section, body in sections.items():
        values = body["ros__parameters"]
        assert not {k for k, v in values.items() if v == ""}, section
        assert not set(values) & set(GIVEN[section.removeprefix("/**/")]), section


@pytest.mark.parametrize("node", list(GIVEN))
def test_the_file_after_p_keeps_the_p_values(node):
    args = ["--ros-args", "-r", "__ns:=/robot1"]
    for k, v in GIVEN[node].items():
        args += ["-p", f"{k}:={v}"]
    args += ["--params-file", str(PARAMS)]
    context = Context()
    rclpy.init(args=args, context=context)
    try:
        n = Node(node, namespace="/robot1", context=context)
        for k, v in GIVEN[node].items():
            n.declare_parameter(k, "")
            assert n.get_parameter(k).value == v, f"{node}: {k}"
        if node == "sim_bridge":  # and the file's own values still apply under a namespace
            n.declare_parameter("mode", "realtime")
            assert n.get_parameter("mode").value == "lockstep"
        n.destroy_node()
    finally:
        rclpy.shutdown(context=context)
