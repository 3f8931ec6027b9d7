# Table 2: the temporal distance d between a state and its TD-aware subgoal (window d +- 5).
name: table2
description: TDSG with subgoal distance d in {5, 10, 15, 20, 30} on the two datasets that rank methods.
preset: cpu
parallel: auto
datasets:
  - {name: pointmaze-giant-navigate, env: pointmaze-giant, path: data/pointmaze-giant-navigate.npz,
     collect: --env pointmaze-giant --kind navigate --steps 1000500 --episode-steps 2001 --seed 0}
  - {name: pointmaze-large-stitch, env: pointmaze-large, path: data/pointmaze-large-stitch.npz,
     collect: --env pointmaze-large --kind stitch --seed 0}
seeds: [0, 1, 2]
methods:
  - {label: tdsg-d5, method: tdsg, overrides: {subgoal_distance: 5.0}}
  - {label: tdsg-d10, method: tdsg, overrides: {subgoal_distance: 10.0}}
  - {label: tdsg-d15, method: tdsg, overrides: {subgoal_distance: 15.0}}
  - {label: tdsg-d20, method: tdsg, overrides: {subgoal_distance: 20.0}}
  - {label: tdsg-d30, method: tdsg, overrides: {subgoal_distance: 30.0}}
eval: {evaluations: 3, table_last: 3, snapshot_every: 5000, suite_episodes: 10, random_pairs: 50, workers: 1}
