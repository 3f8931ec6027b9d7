# Topic map for `tdsg bag convert --map config/bag_map_odom.yaml`: the PointMaze observation
# [x, y, vx, vy] rebuilt from nav_msgs/Odometry instead of the flat /tdsg/observation topic.
# The same pattern fits a real wheeled robot: odometry pose/twist in, velocity command out.
observation:
  - topic: /odom
    type: nav_msgs/msg/Odometry
    fields: [pose.pose.position.x, pose.pose.position.y, twist.twist.linear.x, twist.twist.linear.y]
    names: [x, y, vx, vy]
action:
  topic: /tdsg/command
  type: std_msgs/msg/Float64MultiArray
  fields: [data]
episode: /tdsg/episode   # every message starts a new trajectory
gap: 1.0                 # s without observations that also starts one
staleness: 0.1           # s: the command must follow its observation within this
min_length: 2            # shorter trajectories are dropped
