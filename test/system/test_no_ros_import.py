"""`tdsg_learning` must import and work in a process where rclpy cannot be imported."""

import subprocess
import sys
import textwrap

# A meta-path finder that makes every rclpy import fail, as on a machine without ROS.
_BLOCK_RCLPY = textwrap.dedent(
    """
    import importlib.abc, sys

    class _NoRos(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "rclpy" or name.startswith("rclpy."):
                raise ImportError("rclpy is blocked in this test")
            return None

    sys.meta_path.insert(0, _NoRos())
    try:
        import rclpy  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("rclpy import was not blocked")
    """
)


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", _BLOCK_RCLPY + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_tdsg_learning_imports_without_rclpy():
    result = _run(
        """
        import importlib, pkgutil
        import tdsg_learning
        names = [m.name for m in pkgutil.walk_packages(tdsg_learning.__path__, "tdsg_learning.")]
        for name in names:
            importlib.import_module(name)
        assert "rclpy" not in sys.modules
        print("imported", len(names) + 1, "modules")
        """
    )
    assert result.returncode == 0, result.stderr
    assert "imported" in result.stdout


def test_cli_help_works_without_rclpy():
    result = _run(
        """
        from tdsg_ros.cli import main
        try:
            main(["--help"])
        except SystemExit as exc:
            assert exc.code == 0
        assert "rclpy" not in sys.modules
        """
    )
    assert result.returncode == 0, result.stderr
    assert "usage: tdsg" in result.stdout


def test_topic_table_and_bag_tools_import_without_rclpy():
    """The topic table and every module of tdsg_ros.bag are ROS-graph-free (rosbags/mcap, no rclpy)."""
    result = _run(
        """
        import importlib, pkgutil
        import tdsg_ros.bag
        from tdsg_ros import topics
        names = ["tdsg_ros.bag." + m.name for m in pkgutil.iter_modules(tdsg_ros.bag.__path__)]
        for name in names:
            importlib.import_module(name)
        assert "rclpy" not in sys.modules
        assert len(names) >= 8, names
        # The bag specs and the converter's default map come from the same table.
        from tdsg_ros.bag import fields, messages
        assert set(messages.TOPICS) == {t.name for t in topics.TABLE}
        assert fields.DEFAULT_MAP["observation"][0]["topic"] == topics.OBSERVATION.name
        print("imported", len(names), "bag modules")
        """
    )
    assert result.returncode == 0, result.stderr
    assert "imported" in result.stdout
