# Issue 15's AntMaze comparison at equal compute: TDSG, HIQL and GCBC on the ant, every job the same
# CPU-minutes. The datasets are collected by the project's own locomotion expert, so train it first:
#   tdsg expert train --env antmaze-medium --out experts/ant [--minutes M --resume ...]
#   tdsg bench configs/bench/antmaze.yaml        (collects, trains, evaluates; resumes when run again)
name: antmaze
description: >
  TDSG, HIQL and GCBC (seed 0) on antmaze medium-navigate and large-navigate, datasets collected
  with BFS waypoints driving experts/ant (OGBench's shapes: 1000 x 1001 steps, torque noise 0.2),
  each job 30 CPU-minutes of its own process (the cpu preset's time budget; TDSG splits it
  psi 35% / VAE 10% / policies 55%), one thread per job, two jobs side by side on 2 cores.
preset: cpu             # 2x256 MLPs, batch 256
minutes: 30             # per job, every method alike (the point-maze table's budget)
clock: cpu              # CPU time of the job's own process: a loaded machine does not shorten a job
parallel: auto          # one single-threaded job per core
threads: 1
results_root: docs/results   # state.json + evals/ are committed, so a later session continues the table
runs_root: runs/bench        # run directories (checkpoints, snapshots) stay out of git
datasets:
  - name: antmaze-medium-navigate
    env: antmaze-medium
    path: data/antmaze-medium-navigate.npz
    collect: --env antmaze-medium --kind navigate --expert experts/ant --seed 0     # 1000 x 1001 steps
  - name: antmaze-large-navigate
    env: antmaze-large
    path: data/antmaze-large-navigate.npz
    collect: --env antmaze-large --kind navigate --expert experts/ant --seed 0      # 1000 x 1001 steps
methods:
  - {method: tdsg, seeds: [0]}
  - {method: hiql, seeds: [0]}
  - {method: gcbc, seeds: [0]}
eval:
  evaluations: 3        # the last 3 snapshots of each run
  table_last: 3         # the table reports the mean of the last 3 evaluations
  snapshot_every: 5000  # steps of the last gradient stage between snapshots
  suite_episodes: 20    # the 5 suite tasks x 20 episodes
  random_pairs: 100     # 100 held-out (start, goal) pairs >= 6 BFS cells apart
  workers: 1            # jobs already run side by side
  seed: 0
