# Issue 29 item 3: does the actors' LayerNorm (TDSG paper §7.2; OGBench's actors have none) buy
# quality? GCBC, whose actor is its only network, with and without it, at equal work (the steps
# that 4 calibrated minutes buy at LayerNorm's rate, so the LayerNorm-free rows get the same steps).
#   tdsg bench configs/bench/actor-layer-norm.yaml        (resumes when run again)
name: actor-layer-norm
description: >
  GCBC on pointmaze-medium-navigate with LayerNorm in the actor (today's default) and without it
  (OGBench's actors), 2 seeds each, each job the steps 4 minutes buy at the calibrated GCBC rate;
  3 snapshot evaluations over the last 20% of training, the table on all 3; 200 random pairs and
  the suite 5 x 20.
preset: cpu             # 2x256 MLPs, batch 256
compute: {minutes: 4, rates: configs/rates/cpu-amd-epyc.json}
parallel: auto
threads: 1
results_root: docs/results
runs_root: runs/bench
datasets:
  - name: pointmaze-medium-navigate
    env: pointmaze-medium
    path: data/pointmaze-medium-navigate.npz
    collect: --env pointmaze-medium --kind navigate --seed 0              # 1000 x 1001 steps
methods:
  - {label: gcbc-layernorm, method: gcbc, seeds: [0, 1]}
  - {label: gcbc-no-layernorm, method: gcbc, seeds: [0, 1], overrides: {actor_layer_norm: false}}
eval:
  evaluations: 3
  snapshot_span: 0.2
  table_last: 3
  suite_episodes: 20
  random_pairs: 200
  workers: 1
  seed: 0
