"""Child processes (nodes, bench jobs, the demo's and bench's CLI stages) import nothing from the
caller's working directory: `python -m` alone puts it first on sys.path, so a `yaml.py` there ran
inside the agent node (issue 30)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from tdsg_learning.util.process import python_module

REPO = Path(__file__).resolve().parents[2]


def test_a_yaml_py_in_the_working_directory_is_not_imported(tmp_path):
    marker = tmp_path / "imported"
    code = f"open({str(marker)!r}, 'a').write('x')\nraise ImportError('not yaml')\n"
    (tmp_path / "yaml.py").write_text(code)
    (tmp_path / "bag").mkdir()
    (tmp_path / "bag" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")  # read with yaml
    argv = ["bag", "info", "bag", "--no-progress"]
    plain = subprocess.run([sys.executable, "-m", "tdsg_ros.cli", *argv], cwd=tmp_path, capture_output=True)
    assert marker.exists(), "the control: plain `python -m` must import the yaml.py here"
    marker.unlink()
    safe = subprocess.run([*python_module("tdsg_ros.cli"), *argv], cwd=tmp_path, capture_output=True,
                          text=True)  # fmt: skip
    assert not marker.exists(), safe.stderr
    assert "not yaml" not in safe.stderr and plain.returncode != 0


def test_every_python_child_is_started_through_python_module():
    """No other `[..., "-m", ...]` command line in the packages: each goes through `python_module`."""
    found = []
    for path in sorted([*(REPO / "tdsg_ros").rglob("*.py"), *(REPO / "tdsg_learning").rglob("*.py")]):
        if path == REPO / "tdsg_learning" / "util" / "process.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            elements = node.elts if isinstance(node, ast.List) else []
            if any(isinstance(e, ast.Constant) and e.value == "-m" for e in elements):
                found.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not found, found
