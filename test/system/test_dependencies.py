"""Every third-party import of the package is declared: a rosdep key in package.xml, or setup.py's
install_requires / extras_require for the packages that have no key (what pip installs).

Without this, `rosdep install --from-paths src --ignore-src` on a fresh Jazzy machine left torch,
mujoco, gymnasium-robotics... uninstalled and the nodes failed with ModuleNotFoundError."""

from __future__ import annotations

import ast
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SOURCES = ("tdsg_ros", "tdsg_learning", "launch")
OWN = {"tdsg_ros", "tdsg_learning"}

# Import name -> rosdep key, each key checked against ros/rosdistro's rosdep/python.yaml (2026-08-22).
# The longest dotted prefix wins: torch.utils.tensorboard needs the tensorboard package as well.
ROSDEP_KEYS = {
    "torch": "python3-pytorch-pip",
    "torch.utils.tensorboard": "python3-tensorboard-pip",
    "numpy": "python3-numpy",
    "mujoco": "python3-mujoco-pip",
    "gymnasium": "python3-gymnasium-pip",
    "gymnasium_robotics": "python3-gymnasium-robotics-pip",
    "rosbags": "python3-rosbags-pip",
    "yaml": "python3-yaml",
    "tqdm": "python3-tqdm",
    "matplotlib": "python3-matplotlib",
    "h5py": "python3-h5py",
    "imageio": "python3-imageio",
    "PIL": "python3-pil",
    "markdown": "python3-markdown",
}
# Import name -> PyPI distribution for the packages rosdep has no key for.
PIP_ONLY = {"safetensors": "safetensors", "threadpoolctl": "threadpoolctl", "zstandard": "zstandard",
            "lz4": "lz4", "ray": "ray"}  # fmt: skip


def _imports() -> dict[str, set[str]]:
    """Every absolute import (module-level or inside a function) -> the files that make it."""
    found: dict[str, set[str]] = {}
    for root in SOURCES:
        for path in (REPO / root).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names: list[str] = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
                for name in names:
                    found.setdefault(name, set()).add(str(path.relative_to(REPO)))
    return found


def _third_party(found: dict[str, set[str]]) -> dict[str, set[str]]:
    return {m: f for m, f in found.items() if m.split(".")[0] not in sys.stdlib_module_names | OWN}


def _exec_depends() -> set[str]:
    return {e.text for e in ET.parse(REPO / "package.xml").getroot().findall("exec_depend")}


def _setup_requirements() -> set[str]:
    """Distribution names in setup.py's install_requires and extras_require (read, not executed)."""
    call = next(n for n in ast.walk(ast.parse((REPO / "setup.py").read_text()))
                if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup")  # fmt: skip
    specs: list[str] = []
    for kw in call.keywords:
        if kw.arg == "install_requires":
            specs += ast.literal_eval(kw.value)
        elif kw.arg == "extras_require":
            specs += [s for group in ast.literal_eval(kw.value).values() for s in group]
    return {re.split(r"[<>=!~; \[]", s, maxsplit=1)[0].lower() for s in specs}


def _declaration(module: str, ros_packages: set[str], pip: set[str]) -> str | None:
    """What declares `module`, or None when nothing does."""
    top = module.split(".")[0]
    if top in ros_packages:  # a ROS package: its own name is the key (rclpy, std_msgs, launch_ros)
        return top
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        key = ROSDEP_KEYS.get(".".join(parts[:n]))
        if key is not None:
            return key if key in ros_packages else None
    dist = PIP_ONLY.get(top)
    return dist if dist is not None and dist in pip else None


def test_every_third_party_import_is_declared():
    deps, pip = _exec_depends(), _setup_requirements()
    missing = {
        module: sorted(files)
        for module, files in _third_party(_imports()).items()
        if _declaration(module, deps, pip) is None
    }
    assert not missing, f"imports with no package.xml key or setup.py requirement: {missing}"


def test_the_scan_sees_the_imports_that_matter():
    """The check above is only as good as its scan: the lazily imported heavy packages, the launch
    file's imports and the keyless ones must all be among what it saw."""
    modules = _third_party(_imports())
    tops = {m.split(".")[0] for m in modules}
    assert {"torch", "mujoco", "gymnasium_robotics", "rosbags", "launch", "launch_ros", "rcl_interfaces",
            "safetensors", "zstandard", "lz4", "h5py", "PIL"} <= tops, sorted(tops)
    assert "torch.utils.tensorboard" in modules


def test_an_undeclared_import_is_reported():
    deps, pip = _exec_depends(), _setup_requirements()
    assert _declaration("torch.nn", deps, pip) == "python3-pytorch-pip"
    assert _declaration("torch.utils.tensorboard", deps, pip) == "python3-tensorboard-pip"
    assert _declaration("lz4.frame", deps, pip) == "lz4"
    assert _declaration("scipy.spatial", deps, pip) is None  # not a dependency: must not pass
    assert _declaration("yaml", deps - {"python3-yaml"}, pip) is None
    assert _declaration("zstandard", deps, pip - {"zstandard"}) is None


def test_keyless_packages_are_in_requirements_txt():
    """`make setup` installs from requirements.txt: the keyless runtime packages must be there too."""
    lines = (REPO / "requirements.txt").read_text().splitlines()
    listed = {re.split(r"[<>=!~; \[]", s.strip(), maxsplit=1)[0].lower() for s in lines if s.strip()}
    pip = _setup_requirements() - {"setuptools", "ray"}  # ray: requirements-cluster.txt
    assert pip <= listed, sorted(pip - listed)
