# Issue 12's comparison at equal compute: every job gets the same CPU-minutes, whatever its method.
#   tdsg bench configs/bench/table1-equal-time.yaml        (resumes when run again)
name: table1-equal-time
description: >
  TDSG, HIQL and GCBC (2 seeds) and GC-IQL (1 seed) on pointmaze medium-navigate, large-stitch and
  giant-navigate, each job 30 CPU-minutes of its own process (the cpu preset's time budget; TDSG
  splits it psi 35% / VAE 10% / policies 55%), one thread per job, two jobs side by side on 2 cores.
preset: cpu             # 2x256 MLPs, batch 256
minutes: 30             # per job, every method alike (>= the 28 core-minutes HIQL took in table1-quick)
clock: cpu              # CPU time of the job's own process: a loaded machine does not shorten a job
parallel: auto          # one single-threaded job per core
threads: 1
results_root: docs/results   # state.json + evals/ are committed, so a later session continues the table
runs_root: runs/bench        # run directories (checkpoints, snapshots) stay out of git
datasets:
  - name: pointmaze-medium-navigate
    env: pointmaze-medium
    path: data/pointmaze-medium-navigate.npz
    collect: --env pointmaze-medium --kind navigate --seed 0              # 1000 x 1001 steps
    overrides:          # the table's TDSG rows predate direct_goal (docs/results/direct-goal);
      tdsg: {direct_goal: false}   # its last TDSG job (seed 1) is evaluated like seed 0 was
  - name: pointmaze-large-stitch
    env: pointmaze-large
    path: data/pointmaze-large-stitch.npz
    collect: --env pointmaze-large --kind stitch --seed 0                 # 5000 x 201 steps
    overrides:          # OGBench's stitch settings (hyperparameters.sh)
      hiql: {actor_p_trajectory: 0.5, actor_p_random: 0.5}
      gciql: {actor_p_trajectory: 0.5, actor_p_random: 0.5}
  - name: pointmaze-giant-navigate
    env: pointmaze-giant
    path: data/pointmaze-giant-navigate.npz
    collect: --env pointmaze-giant --kind navigate --steps 1000500 --episode-steps 2001 --seed 0   # 500 x 2001
methods:
  - {method: tdsg, seeds: [0, 1]}
  - {method: hiql, seeds: [0, 1]}
  - {method: gcbc, seeds: [0, 1]}
  - {method: gciql, seeds: [0]}
eval:
  evaluations: 3        # the last 3 snapshots of each run
  table_last: 3         # the table reports the mean of the last 3 evaluations
  snapshot_every: 5000  # steps of the last gradient stage between snapshots
  suite_episodes: 20    # the 5 suite tasks x 20 episodes
  random_pairs: 100     # 100 held-out (start, goal) pairs >= 6 BFS cells apart
  far_pairs: 100        # 100 pairs >= 15 BFS cells apart (large and giant; medium has none)
  workers: 1            # jobs already run side by side
  seed: 0
