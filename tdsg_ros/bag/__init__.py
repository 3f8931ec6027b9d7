"""rosbag2/MCAP I/O without a ROS graph: read, write, CDR, fields, bag → dataset, oracle collection."""
