"""tdsg_ros: rclpy nodes, message conversion and rosbag2/MCAP I/O for TDSG.

Importing this package does not import rclpy; only the node modules do, so bag
I/O and the `tdsg` CLI work without a ROS graph.
"""

__version__ = "0.1.0"
