# Figure 6: anchor selection, Alg. 2 against k-means with as many (1x) and twice as many (2x) centroids.
# (The paper's VQ-VAE codebook variant is not implemented.)
name: figure6
description: TDSG with anchors from Alg. 2 (tdsg), k-means 1x and k-means 2x in TD space.
preset: cpu
parallel: auto
datasets:
  - {name: pointmaze-giant-navigate, env: pointmaze-giant, path: data/pointmaze-giant-navigate.npz,
     collect: --env pointmaze-giant --kind navigate --steps 1000500 --episode-steps 2001 --seed 0}
  - {name: pointmaze-large-stitch, env: pointmaze-large, path: data/pointmaze-large-stitch.npz,
     collect: --env pointmaze-large --kind stitch --seed 0}
seeds: [0, 1, 2]
methods:
  - {label: tdsg, method: tdsg, overrides: {anchor_method: tdsg}}
  - {label: kmeans-1x, method: tdsg, overrides: {anchor_method: kmeans1x}}
  - {label: kmeans-2x, method: tdsg, overrides: {anchor_method: kmeans2x}}
eval: {evaluations: 3, table_last: 3, snapshot_every: 5000, suite_episodes: 10, random_pairs: 50, workers: 1}
