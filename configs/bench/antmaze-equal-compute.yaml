# Issue 28's AntMaze comparison at equal WORK: TDSG, HIQL and GCBC on the ant, each job the steps
# that 240 minutes buy at the calibrated rates (configs/rates/cpu-amd-epyc.json), 2 seeds. The
# datasets are collected with --noise 1.0 in OGBench's torque units (σ = 0.2 on gymnasium's gear-150
# actions, 5x OGBench's 6 N·m; ~1.9 falls per 1000 steps with experts/ant): the diagnosis measured
# better low levels on it than on OGBench's own noise (the default, 0.2).
#   tdsg bench configs/bench/antmaze-equal-compute.yaml [--only antmaze-medium-navigate/tdsg/seed0]
# antmaze.yaml (30 CPU-minutes per job, the older noise) stays as the record it is.
name: antmaze-equal-compute
description: >
  TDSG (torso-frame low level, targets capped at the goal), HIQL (torso-frame low level) and GCBC (torso-frame inputs), seeds 0, 1, on
  antmaze medium-navigate and large-navigate, datasets collected with BFS waypoints driving
  experts/ant with torque noise --noise 1.0, each job the steps 240 minutes buy at the calibrated
  rates (TDSG split psi 35% / VAE 10% / policies 55%); 5 snapshot evaluations over the last 20%,
  the table on the last 3; suite 5 x 20 and 200 random pairs.
preset: cpu             # 2x256 MLPs, batch 256
compute: {minutes: 240, rates: configs/rates/cpu-amd-epyc.json}
parallel: auto
threads: 1
results_root: docs/results
runs_root: runs/bench
datasets:
  - name: antmaze-medium-navigate
    env: antmaze-medium
    path: data/antmaze-medium-navigate-noise1.npz
    # --noise 1.0 (5x OGBench's torque noise): torso-frame GCBC reached 90% of one-cell waypoints at
    # 100k steps on such data against 68% on OGBench's noise (docs/results/antmaze-diagnosis).
    collect: --env antmaze-medium --kind navigate --expert experts/ant --noise 1.0 --seed 0     # 1000 x 1001 steps
  - name: antmaze-large-navigate
    env: antmaze-large
    path: data/antmaze-large-navigate-noise1.npz
    collect: --env antmaze-large --kind navigate --expert experts/ant --noise 1.0 --seed 0      # 1000 x 1001 steps
# Inputs from docs/results/antmaze-diagnosis: torso-frame (egocentric) inputs took a short-horizon
# GCBC from 0-2% to 68% of one-cell waypoints at 100k steps; obs_norm did worse than raw (0%).
# Every method gets the torso-frame low level: HIQL's ego_low_level (subgoal = xy offset, not in
# OGBench) keeps the comparison about the hierarchy, not about the inputs.
methods:
  - {method: tdsg, seeds: [0, 1], overrides: {low_inputs: ego_subgoal, high_cap_at_goal: true}}
  - {method: hiql, seeds: [0, 1], overrides: {ego_low_level: true}}
  - {method: gcbc, seeds: [0, 1], overrides: {ego_inputs: true}}
eval:
  evaluations: 5
  snapshot_span: 0.2
  table_last: 3
  suite_episodes: 20
  random_pairs: 200
  workers: 1
  seed: 0
