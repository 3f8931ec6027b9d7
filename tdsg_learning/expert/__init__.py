"""The AntMaze locomotion expert: a goal-direction controller trained online with SAC.

The ant (gymnasium-robotics' AntMaze body: gymnasium's `ant.xml`, 8 torque motors) learns to
walk in a commanded world-frame direction. The collector (issue 15, item 2) then drives it with
BFS waypoints through the maze, exactly as OGBench made its AntMaze data.

Modules, bottom up:
- `features`: the expert's input (the ant's proprioceptive state and the direction, both in the
  torso frame) from the env's 29-dim observation.
- `arena`: the ant on an open floor, stepped with MuJoCo directly (the training world).
- `replay`: the replay buffer (numpy, preallocated).
- `sac`: the SAC agent (config, networks, losses).
- `train`: the online training loop (checkpoints, exact resume, metrics, time budget).
- `model`: a trained expert loaded from its directory (`Expert.act`), no pickle.
- `evaluate`: speed toward commanded directions and one-cell waypoint success in a maze.
"""
