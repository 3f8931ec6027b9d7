<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tdsg_ros</name>
  <version>0.1.0</version>
  <description>Offline hierarchical goal-reaching policies (TDSG: temporal distance-aware subgoal generation) trained from rosbag2/MCAP logs, run as rclpy nodes.</description>
  <maintainer email="tdsg-dev@example.com">tdsg_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <!-- launch/tdsg.launch.py; `tdsg ros up` starts the same graph without them -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <!-- Python dependencies as rosdep keys (checked against ros/rosdistro rosdep/python.yaml, 2026-08-22):
       `rosdep install` from the workspace installs them (the -pip keys from PyPI).
       torch: the pip key, not python3-torch (Ubuntu's build is years behind the torch==2.13.0 this
       package is tested with). Packages without a key (safetensors, threadpoolctl, zstandard, lz4)
       are in setup.py install_requires and requirements.txt. -->
  <exec_depend>python3-pytorch-pip</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-mujoco-pip</exec_depend>
  <exec_depend>python3-gymnasium-pip</exec_depend>
  <exec_depend>python3-gymnasium-robotics-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-h5py</exec_depend>
  <exec_depend>python3-imageio</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-markdown</exec_depend>
  <exec_depend>python3-tensorboard-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
