# A few-minute end-to-end check of the whole bench pipeline (collect -> bag convert -> train with
# snapshots -> evaluate -> tables and plots) on a small real dataset with the tiny preset.
# The numbers it prints say nothing about the methods: the tiny preset trains toy networks.
name: smoke
description: Pipeline smoke test (tiny preset, 20 x 1001 steps of pointmaze-medium, TDSG and HIQL, 1 seed).
preset: tiny
parallel: auto
datasets:
  - name: pointmaze-medium-navigate-20k
    env: pointmaze-medium
    path: data/pointmaze-medium-navigate-20k.npz
    collect: --env pointmaze-medium --kind navigate --steps 20020 --seed 0
methods:
  - {method: tdsg, seeds: [0]}
  - {method: hiql, seeds: [0]}
eval: {evaluations: 3, table_last: 3, snapshot_every: 100, suite_episodes: 2, random_pairs: 10, workers: 1}
