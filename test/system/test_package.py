"""The package builds with colcon and its executables resolve exactly as `ros2 run tdsg_ros <exe>` does."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
EXECUTABLES = ["sim_bridge", "planner", "controller", "agent", "managed_agent", "recorder", "tdsg"]


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> Path:
    """`colcon build` of a copy of the package (the repo's own build/ and install/ stay untouched)."""
    root = tmp_path_factory.mktemp("colcon")
    src = root / "src" / "tdsg_ros"
    shutil.copytree(
        REPO,
        src,
        ignore=shutil.ignore_patterns(
            ".venv", "build", "install", "log", ".git", "runs", "results", "*.egg-info"
        ),
    )
    venv_bin = Path(sys.executable).parent
    colcon = shutil.which("colcon", path=str(venv_bin)) or shutil.which("colcon")
    assert colcon, "colcon not found next to the test interpreter; run `make setup`"
    env = dict(os.environ, PATH=f"{venv_bin}{os.pathsep}{os.environ['PATH']}")
    result = subprocess.run(
        [colcon, "build", "--base-paths", str(root / "src"), "--build-base", str(root / "build"),
         "--install-base", str(root / "install")],
        cwd=root, env=env, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "1 package finished" in result.stdout, result.stdout
    return root / "install"


def test_package_xml_is_ament_python_format3():
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "tdsg_ros"
    assert root.find("export/build_type").text == "ament_python"
    maintainer = root.find("maintainer")
    email = maintainer.get("email")
    assert "@" in email and "." in email.split("@")[1], email
    deps = {e.text for e in root.findall("exec_depend")}
    assert {"rclpy", "std_msgs", "geometry_msgs", "sensor_msgs", "nav_msgs", "visualization_msgs",
            "rosgraph_msgs", "std_srvs", "tf2_msgs"} <= deps


def _resolve_like_ros2_run(install: Path, executable: str) -> Path:
    """What `ros2 run` does: ament index lookup of the package prefix, then lib/<pkg>/<exe>."""
    prefix_path = str(install / "tdsg_ros")
    code = (
        "from ament_index_python.packages import get_package_prefix;"
        "print(get_package_prefix('tdsg_ros'))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], env=dict(os.environ, AMENT_PREFIX_PATH=prefix_path),
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stderr
    prefix = Path(result.stdout.strip())
    assert prefix == install / "tdsg_ros"
    return prefix / "lib" / "tdsg_ros" / executable


def test_executables_resolve_like_ros2_run(colcon_install):
    for exe in EXECUTABLES:
        path = _resolve_like_ros2_run(colcon_install, exe)
        assert path.is_file(), f"{path} missing"
        assert os.access(path, os.X_OK), f"{path} not executable"
    share = colcon_install / "tdsg_ros" / "share" / "tdsg_ros"
    assert (share / "package.xml").is_file()
    assert any((share / "launch").glob("*.launch.py")), "launch file not installed"
    assert any((share / "config").glob("*.yaml")), "params YAML not installed"
    # The RViz layout: fixed frame map and the topics of the table, with the table's durability.
    import yaml

    from tdsg_ros import topics as T

    rviz = yaml.safe_load((share / "config" / "tdsg.rviz").read_text())
    manager = rviz["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == "map"
    shown = {d["Topic"]["Value"]: d["Topic"] for d in manager["Displays"] if "Topic" in d}
    assert {T.MAP.name, T.MARKERS.name, T.ODOM.name, T.GOAL_POSE.name} <= set(shown)
    for name, topic in shown.items():
        latched = T.BY_NAME[name].latched
        assert topic["Durability Policy"] == ("Transient Local" if latched else "Volatile"), name
    classes = {d["Class"] for d in manager["Displays"]}
    assert {"rviz_default_plugins/TF", "rviz_default_plugins/Map"} <= classes
    goal_tool = next(t for t in manager["Tools"] if t["Class"] == "rviz_default_plugins/SetGoal")
    assert goal_tool["Topic"]["Value"] == T.GOAL_POSE.name


@pytest.mark.ros
def test_installed_node_starts_and_exits_cleanly_on_sigint(colcon_install):
    import rclpy

    exe = _resolve_like_ros2_run(colcon_install, "sim_bridge")
    env = dict(os.environ, AMENT_PREFIX_PATH=str(colcon_install / "tdsg_ros"))
    proc = subprocess.Popen([str(exe), "--ros-args", "-p", "env:=pointmaze-medium"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    node = rclpy.create_node("package_test_probe")
    try:
        deadline = time.monotonic() + 60
        seen = False
        while time.monotonic() < deadline and proc.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.2)
            if "sim_bridge" in node.get_node_names():
                seen = True
                break
        assert seen, f"sim_bridge node never appeared on the graph (rc={proc.poll()})"
        # The name shows as soon as the node object exists; its reset service is made last, once
        # the simulator is built. Interrupting before that would test a half-started node.
        services: list[str] = []
        while time.monotonic() < deadline and proc.poll() is None and "/sim_bridge/reset" not in services:
            rclpy.spin_once(node, timeout_sec=0.2)
            services = [n for n, _ in node.get_service_names_and_types_by_node("sim_bridge", "/")]
        assert "/sim_bridge/reset" in services, f"sim_bridge never offered its reset service: {services}"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
        node.destroy_node()
        rclpy.try_shutdown()
