# ROS parameters of the tdsg nodes (ros2 run ... --ros-args --params-file config/tdsg.yaml,
# `tdsg ros up --params-file`, or launch/tdsg.launch.py). Values here are the defaults. What has
# no default (run, output) or a derived one (env, map, frame_prefix) is only described, commented
# out: a params file given after `-p run:=RUN` would otherwise blank it. Keys are `/**/NODE` so
# the file applies under any namespace (`-r __ns:=/robot1`).
/**/sim_bridge:
  ros__parameters:
    env: pointmaze-medium     # maze env to simulate (with `map`: the family, pointmaze or antmaze)
    # map:                    # a ROS map (config/maps/office.yaml) or text grid as the maze
    mode: lockstep            # lockstep: one step per command; realtime: fixed-rate timer
    seed: 0                   # reset seed of the next episode (advanced by one per reset)
    task_id: 0                # 0: random start and goal; 1..5: the env's evaluation task
    max_steps: 0              # steps per episode (0: 2000 on giant, 1000 elsewhere)
    rate_hz: 0.0              # realtime step rate (0: 1/dt, sim time = wall time)
    command_timeout: 0.2      # realtime: seconds before a missing command becomes zero
    # frame_prefix:           # prefix of the TF frames map/odom/base_link (unset: from the namespace,
    #                           robot1/ under /robot1; "/": none)
    max_speed: 1.0            # cmd_vel: desired speed limit per axis, m/s
    velocity_gain: 5.0        # cmd_vel: force per m/s of velocity error
/**/planner:
  ros__parameters:
    # run:                    # run directory from `tdsg train` (required: -p run:=RUN)
    # env:                    # env for /goal_pose conversion (unset: the run's env)
    # frame_prefix:           # as the sim bridge's
    # frame_id:               # frame of the RViz markers (unset: <frame_prefix>map)
    markers: true             # publish /tdsg/markers
    marker_rate_hz: 10.0      # subgoal marker rate (wall time, off the per-step callback)
    marker_every: 1           # with marker_rate_hz 0: subgoal marker every N steps
    goal_wait: 0.5            # s (wall) an observation that comes before any goal waits for one
    sync: true                # camera runs reading state frames (HIQL): k-th frame with k-th observation
    frame_timeout: 0.5        # camera runs: s (wall) an observation waits for its frame (then empty)
    # deploy:                 # deployment settings (unset: the run's), as `tdsg eval --set`, e.g.
    #   direct_goal: false    #   TDSG; give the controller the same (tdsg ros up --set sets both)
/**/controller:
  ros__parameters:
    # run:                    # run directory from `tdsg train` (required: -p run:=RUN)
    sync: true                # lockstep pairing (k-th subgoal with k-th observation); false for realtime
    subgoal_timeout: 0.5      # seconds before a subgoal is stale (zero command)
    command_interface: array  # array: tdsg/command; twist: cmd_vel (runs trained on /cmd_vel logs)
    # deploy:                 # as the planner's
/**/recorder:
  ros__parameters:
    # output:                 # new bag directory (required: -p output:=BAG)
    stamp_source: source      # bag stamps: source (DDS send time), reception or callback time
