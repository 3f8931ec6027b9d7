"""ament_python build for tdsg_ros: ships the `tdsg_ros` nodes and the ROS-free `tdsg_learning` library."""

import os
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "tdsg_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["tdsg_ros", "tdsg_ros.*", "tdsg_learning", "tdsg_learning.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*")),
        (f"share/{PACKAGE}/config", [f for f in glob("config/*") if os.path.isfile(f)]),  # .yaml, .rviz
        (f"share/{PACKAGE}/config/maps", glob("config/maps/*")),
    ],
    # Only what has no rosdep key (package.xml declares the rest for `rosdep install`): pip resolves
    # these, rosdep cannot. zstandard/lz4: MCAP chunk compression, read and written directly.
    install_requires=["setuptools", "safetensors", "threadpoolctl>=3.1", "zstandard", "lz4"],
    extras_require={"cluster": ["ray==2.60.0"]},  # tdsg bench --backend ray (requirements-cluster.txt)
    zip_safe=True,
    maintainer="tdsg_ros developers",
    maintainer_email="tdsg-dev@example.com",
    description="TDSG offline hierarchical RL from rosbag2/MCAP logs, with rclpy nodes",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "sim_bridge = tdsg_ros.nodes.sim_bridge:main",
            "planner = tdsg_ros.nodes.planner:main",
            "controller = tdsg_ros.nodes.controller:main",
            "agent = tdsg_ros.nodes.agent:main",
            "managed_agent = tdsg_ros.nodes.managed_agent:main",
            "recorder = tdsg_ros.nodes.recorder:main",
            "tdsg = tdsg_ros.cli:main",
        ],
    },
)
