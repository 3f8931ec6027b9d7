# Issue 12.3: what makes TDSG's low level learn faster, at equal compute (one time budget for every row).
#   tdsg bench configs/bench/low-level-ablation.yaml        (resumes when run again)
name: low-level-ablation
description: >
  TDSG's low-level options on pointmaze-medium-navigate (1 seed, 12 CPU-minutes per job): the paper's
  recipe (actor directions sampled from pi^h), pi^h's mean, hindsight directions, EMA actors,
  advantage normalisation and a softer beta. The winner becomes the default; table1-equal-time then
  checks it on other mazes and seeds.
preset: cpu
minutes: 12
clock: cpu
parallel: auto
threads: 1
results_root: docs/results   # state.json + evals/ are committed, so a later session continues the table
runs_root: runs/bench        # run directories (checkpoints, snapshots) stay out of git
datasets:
  - name: pointmaze-medium-navigate
    env: pointmaze-medium
    path: data/pointmaze-medium-navigate.npz
    collect: --env pointmaze-medium --kind navigate --seed 0              # 1000 x 1001 steps
methods:
  - {label: paper, method: tdsg, seeds: [0], overrides: {direction_sample: true}}
  - {label: mean, method: tdsg, seeds: [0], overrides: {direction_sample: false}}
  - {label: mean-hindsight, method: tdsg, seeds: [0], overrides: {direction_sample: false, low_hindsight: 0.5}}
  - {label: mean-hindsight-ema, method: tdsg, seeds: [0],
     overrides: {direction_sample: false, low_hindsight: 0.5, actor_ema: 0.999}}
  - {label: mean-advnorm-beta3, method: tdsg, seeds: [0],
     overrides: {direction_sample: false, low_adv_norm: true, low_beta: 3.0}}
  - {label: mean-beta3, method: tdsg, seeds: [0], overrides: {direction_sample: false, low_beta: 3.0}}
eval:
  evaluations: 3
  table_last: 3
  snapshot_every: 2000
  suite_episodes: 10
  random_pairs: 50
  workers: 1
  seed: 0
