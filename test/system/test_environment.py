"""The test process itself runs in the environment DESIGN §2 prescribes."""

import os


def test_ros_environment_isolated():
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    domain = int(os.environ["ROS_DOMAIN_ID"])
    assert 1 <= domain <= 100
    assert os.environ["MUJOCO_GL"] == "egl"
