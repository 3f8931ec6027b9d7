# Issue 12: does a faster ψ target help where a CPU budget buys ψ few steps? One time budget for every row.
#   tdsg bench configs/bench/psi-ablation.yaml        (resumes when run again)
name: psi-ablation
description: >
  TDSG with psi_target_tau 0.02 (ψ's target network 4x faster than the 0.005 of every other target)
  on pointmaze large-stitch and giant-navigate, seed 1, 30 CPU-minutes per job as in
  table1-equal-time, whose seed-1 TDSG rows (the same datasets, seed, budget and CPU) are the
  baseline. benchmarks/psi_quality.py motivated it: at 420 CPU-s of ψ alone on large-stitch, the
  ranking of maze distances (Spearman, all pairs) was 0.80 with the faster target and 0.49 without.
preset: cpu
minutes: 30
clock: cpu
parallel: auto
threads: 1
results_root: docs/results   # state.json + evals/ are committed, so a later session continues the table
runs_root: runs/bench        # run directories (checkpoints, snapshots) stay out of git
datasets:
  - name: pointmaze-large-stitch
    env: pointmaze-large
    path: data/pointmaze-large-stitch.npz
    collect: --env pointmaze-large --kind stitch --seed 0                 # 5000 x 201 steps
  - name: pointmaze-giant-navigate
    env: pointmaze-giant
    path: data/pointmaze-giant-navigate.npz
    collect: --env pointmaze-giant --kind navigate --steps 1000500 --episode-steps 2001 --seed 0   # 500 x 2001
methods:
  - {label: psi-tau02, method: tdsg, seeds: [1], overrides: {psi_target_tau: 0.02}}
eval:
  evaluations: 3        # the last 3 snapshots of each run
  table_last: 3         # the table reports the mean of the last 3 evaluations
  snapshot_every: 5000  # steps of the last gradient stage between snapshots
  suite_episodes: 20    # the 5 suite tasks x 20 episodes
  random_pairs: 100     # 100 held-out (start, goal) pairs >= 6 BFS cells apart
  far_pairs: 100        # 100 pairs >= 15 BFS cells apart
  workers: 1            # jobs already run side by side
  seed: 0
