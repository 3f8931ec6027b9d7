# Table 4: where the low-level actor's direction vector comes from.
name: table4
description: TDSG's low-level direction from the unit sphere (uniform), the TD-aware sample (dataset) or pi^h (policy).
preset: cpu
parallel: auto
datasets:
  - {name: pointmaze-giant-navigate, env: pointmaze-giant, path: data/pointmaze-giant-navigate.npz,
     collect: --env pointmaze-giant --kind navigate --steps 1000500 --episode-steps 2001 --seed 0}
  - {name: pointmaze-large-stitch, env: pointmaze-large, path: data/pointmaze-large-stitch.npz,
     collect: --env pointmaze-large --kind stitch --seed 0}
seeds: [0, 1, 2]
methods:
  - {label: uniform, method: tdsg, overrides: {direction: uniform}}
  - {label: dataset, method: tdsg, overrides: {direction: dataset}}
  - {label: policy, method: tdsg, overrides: {direction: policy}}
eval: {evaluations: 3, table_last: 3, snapshot_every: 5000, suite_episodes: 10, random_pairs: 50, workers: 1}
