# The issue's quick Table 1: the two datasets that rank methods, plus a sanity row.
#   tdsg bench configs/bench/table1-quick.yaml        (resumes when run again)
name: table1-quick
description: >
  TDSG vs HIQL (2 seeds), GC-IQL and GCBC (1 seed) on pointmaze-large-stitch and
  pointmaze-giant-navigate, cpu preset; pointmaze-medium-navigate as a sanity row
  (TDSG and HIQL should both be >= 95% there). tdsg-equal-time: TDSG trained for about
  HIQL's time (psi 60k + VAE 10k + policies 40k steps instead of the preset's 20k + 10k + 15k).
preset: cpu-steps      # the step counts this table was run with (cpu is now a time budget)
parallel: auto          # one single-threaded job per core
threads: 1
datasets:
  - name: pointmaze-large-stitch
    env: pointmaze-large
    path: data/pointmaze-large-stitch.npz
    collect: --env pointmaze-large --kind stitch --seed 0                 # 5000 x 201 steps
    overrides:          # OGBench's stitch settings (hyperparameters.sh)
      hiql: {actor_p_trajectory: 0.5, actor_p_random: 0.5}
      gciql: {actor_p_trajectory: 0.5, actor_p_random: 0.5}
      gcivl: {actor_p_trajectory: 0.5, actor_p_random: 0.5}
  - name: pointmaze-giant-navigate
    env: pointmaze-giant
    path: data/pointmaze-giant-navigate.npz
    collect: --env pointmaze-giant --kind navigate --steps 1000500 --episode-steps 2001 --seed 0   # 500 x 2001
  - name: pointmaze-medium-navigate
    env: pointmaze-medium
    path: data/pointmaze-medium-navigate.npz
    collect: --env pointmaze-medium --kind navigate --seed 0              # 1000 x 1001 steps
    methods: [tdsg, hiql, tdsg-equal-time]
    seeds: [0]          # a sanity check, one seed each
methods:
  - {method: tdsg, seeds: [0, 1]}
  - {method: hiql, seeds: [0, 1]}
  - {method: gciql, seeds: [0]}
  - {method: gcbc, seeds: [0]}
  # TDSG given HIQL's training time: the cpu preset's TDSG (psi 20k + VAE 10k + policies 15k steps)
  # takes ~12 core-minutes against HIQL's ~28 (60k steps); psi 60k + policies 40k is ~26.
  - {label: tdsg-equal-time, method: tdsg, seeds: [0, 1], overrides: {psi_steps: 60000, rl_steps: 40000}}
eval:
  evaluations: 3        # snapshots at the end and 2 x snapshot_every before it
  table_last: 3         # the table reports the mean of the last 3 evaluations
  snapshot_every: 5000  # = the cpu preset's checkpoint interval
  suite_episodes: 10    # the 5 suite tasks x 10 episodes
  random_pairs: 50      # 50 held-out (start, goal) pairs >= 6 BFS cells apart
  workers: 1            # jobs already run side by side
  seed: 0
