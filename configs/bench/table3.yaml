# Table 3: component ablations (TD-aware subgoal sampling, anchor states, subgoal encoder/decoder).
name: table3
description: >
  TDSG with each combination of TD-aware sampling (td), anchors (anchor) and the
  subgoal VAE (vae) switched on or off; "none" is fixed-step subgoals predicted directly in TD space.
preset: cpu
parallel: auto
datasets:
  - {name: pointmaze-giant-navigate, env: pointmaze-giant, path: data/pointmaze-giant-navigate.npz,
     collect: --env pointmaze-giant --kind navigate --steps 1000500 --episode-steps 2001 --seed 0}
  - {name: pointmaze-large-stitch, env: pointmaze-large, path: data/pointmaze-large-stitch.npz,
     collect: --env pointmaze-large --kind stitch --seed 0}
seeds: [0, 1, 2]
methods:
  - {label: none, method: tdsg, overrides: {td_aware_sampling: false, use_anchors: false, use_subgoal_vae: false}}
  - {label: td, method: tdsg, overrides: {td_aware_sampling: true, use_anchors: false, use_subgoal_vae: false}}
  - {label: anchor, method: tdsg, overrides: {td_aware_sampling: false, use_anchors: true, use_subgoal_vae: false}}
  - {label: vae, method: tdsg, overrides: {td_aware_sampling: false, use_anchors: false, use_subgoal_vae: true}}
  - {label: anchor+vae, method: tdsg, overrides: {td_aware_sampling: false, use_anchors: true, use_subgoal_vae: true}}
  - {label: td+anchor, method: tdsg, overrides: {td_aware_sampling: true, use_anchors: true, use_subgoal_vae: false}}
  - {label: td+vae, method: tdsg, overrides: {td_aware_sampling: true, use_anchors: false, use_subgoal_vae: true}}
  - {label: td+anchor+vae, method: tdsg, overrides: {td_aware_sampling: true, use_anchors: true, use_subgoal_vae: true}}
eval: {evaluations: 3, table_last: 3, snapshot_every: 5000, suite_episodes: 10, random_pairs: 50, workers: 1}
