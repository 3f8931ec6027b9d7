# Issue 27's comparison at equal WORK: every job gets the step counts that 30 minutes buy at the
# committed, calibrated rates (configs/rates/cpu-amd-epyc.json; tdsg bench --calibrate), so its
# result no longer depends on the machine or its load, and two machines produce the same table.
#   tdsg bench configs/bench/table1-equal-compute.yaml        (resumes when run again)
# table1-equal-time (30 CPU-minutes per job, whatever they bought) stays as the record it is.
name: table1-equal-compute
description: >
  TDSG, HIQL and GCBC on pointmaze medium-navigate (2 seeds), large-stitch and giant-navigate
  (3 seeds), plus TDSG ablation rows (targets capped at the goal, Polyak-averaged actors from half-way
  through the policies stage, a cosine lr decay over each stage's last 20%, anchor spacing delta = d;
  delta 10 and 7.5: anchor-spacing.yaml), each job the steps 30 minutes buy at the calibrated rates (TDSG split psi 35% /
  VAE 10% / policies 55%); 5 snapshot evaluations over the last 20% of the last stage, the table on
  the last 3; 200 random pairs (primary), 100 far pairs and the suite 5 x 20 beside them.
preset: cpu             # 2x256 MLPs, batch 256
compute: {minutes: 30, rates: configs/rates/cpu-amd-epyc.json}
parallel: auto          # one single-threaded job per core
threads: 1
results_root: docs/results   # state.json + evals/ are committed, so a later session continues the table
runs_root: runs/bench        # run directories (checkpoints, snapshots) stay out of git
datasets:
  - name: pointmaze-medium-navigate
    env: pointmaze-medium
    path: data/pointmaze-medium-navigate.npz
    collect: --env pointmaze-medium --kind navigate --seed 0              # 1000 x 1001 steps
    seeds: [0, 1]
  - name: pointmaze-large-stitch
    env: pointmaze-large
    path: data/pointmaze-large-stitch.npz
    collect: --env pointmaze-large --kind stitch --seed 0                 # 5000 x 201 steps
    overrides:          # OGBench's stitch settings (hyperparameters.sh)
      hiql: {actor_p_trajectory: 0.5, actor_p_random: 0.5}
  - name: pointmaze-giant-navigate
    env: pointmaze-giant
    path: data/pointmaze-giant-navigate.npz
    collect: --env pointmaze-giant --kind navigate --steps 1000500 --episode-steps 2001 --seed 0   # 500 x 2001
methods:
  - {method: tdsg, seeds: [0, 1, 2]}
  - {method: hiql, seeds: [0, 1, 2]}
  - {method: gcbc, seeds: [0, 1, 2]}
  # Learner options of issue 27 item 3, one row each, same work, seed 0 first:
  - {label: tdsg-cap, method: tdsg, seeds: [0, 1], overrides: {high_cap_at_goal: true}}
  - {label: tdsg-ema, method: tdsg, seeds: [0, 1], overrides: {actor_ema: 0.999, actor_ema_start: 0.5}}
  - {label: tdsg-lrdecay, method: tdsg, seeds: [0, 1], overrides: {lr_decay_last: 0.2}}   # cosine to 0
  - {label: tdsg-delta15, method: tdsg, seeds: [0, 1], overrides: {anchor_delta: 15.0}}
eval:
  evaluations: 5        # 5 snapshots ...
  snapshot_span: 0.2    # ... spread over the last 20% of the last gradient stage
  table_last: 3         # the table reports the mean of the last 3 evaluations
  suite_episodes: 20    # the 5 suite tasks x 20 episodes
  random_pairs: 200     # 200 held-out (start, goal) pairs >= 6 BFS cells apart: the primary figure
  far_pairs: 100        # 100 pairs >= 15 BFS cells apart (large and giant; medium has none)
  workers: 1            # jobs already run side by side
  seed: 0
