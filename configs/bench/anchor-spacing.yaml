# Issue 27 item 3: anchor spacing delta against the subgoal distance d, at equal WORK. The navigation
# defaults have delta = 20 > d = 15 (anchors further apart than the high level's subgoals, so the
# nearest anchor of a subgoal can lie ~10 TD units from it); this asks whether delta <= d helps.
# Every job gets the step counts 30 minutes buy at the committed, calibrated rates (as table1-equal-compute),
# so the rows differ only in delta; the one-shot anchor stage's cost (more anchors at smaller delta)
# is not charged to the budget.
#   tdsg bench configs/bench/anchor-spacing.yaml --dry-run   (the jobs and each one's steps)
#   tdsg bench configs/bench/anchor-spacing.yaml             (resumes when run again)
name: anchor-spacing
description: >
  TDSG on pointmaze-medium-navigate with anchor spacing delta = 20 (the default), 10 and 7.5 against
  the subgoal distance d = 15, 2 seeds each, every job the steps 30 minutes buy at the calibrated rates
  (psi 35% / VAE 10% / policies 55%); 5 snapshot evaluations over the last 20% of the policies stage,
  the table on the last 3; 200 random pairs (primary) and the suite 5 x 20.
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
methods:
  - {label: tdsg-delta20, method: tdsg, seeds: [0, 1], overrides: {anchor_delta: 20.0}}
  - {label: tdsg-delta10, method: tdsg, seeds: [0, 1], overrides: {anchor_delta: 10.0}}
  - {label: tdsg-delta7.5, method: tdsg, seeds: [0, 1], overrides: {anchor_delta: 7.5}}
eval:
  evaluations: 5        # 5 snapshots ...
  snapshot_span: 0.2    # ... spread over the last 20% of the last gradient stage
  table_last: 3         # the table reports the mean of the last 3 evaluations
  suite_episodes: 20    # the 5 suite tasks x 20 episodes
  random_pairs: 200     # 200 held-out (start, goal) pairs >= 6 BFS cells apart: the primary figure
  workers: 1            # jobs already run side by side
  seed: 0
