# The paper's Table 1 on our maze datasets: every method, 3 seeds, medium/large/giant x navigate/stitch.
# Paper-scale networks and steps (preset `paper`) are for GPUs; `tdsg bench --preset cpu` sizes it for CPUs.
name: table1
description: >
  TDSG against GC-IQL, GCIVL, HILP, HILP-Plan, GCBC and HIQL on pointmaze
  medium/large/giant x navigate/stitch (OGBench recipes), 3 seeds each.
preset: paper
parallel: auto
threads: 1
datasets:
  - {name: pointmaze-medium-navigate, env: pointmaze-medium, path: data/pointmaze-medium-navigate.npz,
     collect: --env pointmaze-medium --kind navigate --seed 0}
  - {name: pointmaze-large-navigate, env: pointmaze-large, path: data/pointmaze-large-navigate.npz,
     collect: --env pointmaze-large --kind navigate --seed 0}
  - {name: pointmaze-giant-navigate, env: pointmaze-giant, path: data/pointmaze-giant-navigate.npz,
     collect: --env pointmaze-giant --kind navigate --steps 1000500 --episode-steps 2001 --seed 0}
  - name: pointmaze-medium-stitch
    env: pointmaze-medium
    path: data/pointmaze-medium-stitch.npz
    collect: --env pointmaze-medium --kind stitch --seed 0
    overrides: &stitch
      hiql: {actor_p_trajectory: 0.5, actor_p_random: 0.5}
      gciql: {actor_p_trajectory: 0.5, actor_p_random: 0.5}
      gcivl: {actor_p_trajectory: 0.5, actor_p_random: 0.5}
  - {name: pointmaze-large-stitch, env: pointmaze-large, path: data/pointmaze-large-stitch.npz,
     collect: --env pointmaze-large --kind stitch --seed 0, overrides: *stitch}
  - {name: pointmaze-giant-stitch, env: pointmaze-giant, path: data/pointmaze-giant-stitch.npz,
     collect: --env pointmaze-giant --kind stitch --seed 0, overrides: *stitch}
seeds: [0, 1, 2]
methods: [tdsg, hiql, gcbc, gciql, gcivl, hilp, hilp_plan]
eval: {evaluations: 3, table_last: 3, snapshot_every: 25000, suite_episodes: 10, random_pairs: 50, workers: 1}
