# Topic map for `tdsg bag convert --map config/bag_map_cmd_vel.yaml`: a velocity-commanded robot's log,
# as `tdsg collect --command twist` writes it and a real wheeled base records it: the observation
# [x, y, vx, vy] from nav_msgs/Odometry, the action = the commanded velocity on /cmd_vel
# (geometry_msgs/Twist linear x, y). A policy trained on it drives the sim bridge through /cmd_vel
# (controller `command_interface: twist`; `tdsg ros up/eval` pick it from the run's dataset).
observation:
  - topic: /odom
    type: nav_msgs/msg/Odometry
    fields: [pose.pose.position.x, pose.pose.position.y, twist.twist.linear.x, twist.twist.linear.y]
    names: [x, y, vx, vy]
action:
  topic: /cmd_vel
  type: geometry_msgs/msg/Twist
  fields: [linear.x, linear.y]
episode: /tdsg/episode   # every message starts a new trajectory
gap: 1.0                 # s without observations that also starts one
staleness: 0.1           # s: the command must follow its observation within this
min_length: 2            # shorter trajectories are dropped
