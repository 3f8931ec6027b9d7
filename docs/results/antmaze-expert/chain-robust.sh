#!/usr/bin/env bash
# Warm starts of experts/ant with torque noise in the arena (issue 28 item 2), run from the repo
# root in the background, one per core: chain-robust.sh NAME CALLS MINUTES --arena K=V ...
# Each call is a resumable `tdsg expert train` of MINUTES CPU-minutes; after each, the weights are
# copied to /work/experts/NAME-snap/STEPS so every snapshot can be evaluated.
set -euo pipefail
name=$1 calls=$2 minutes=$3; shift 3
out=/work/experts/$name
mkdir -p "$out-snap"
for ((i = 0; i < calls; i++)); do
  if [[ -e $out/checkpoints/latest.pt ]]; then
    tdsg expert train --env antmaze-medium --out "$out" --resume --steps 1000000 --minutes "$minutes" --no-progress
  else
    tdsg expert train --env antmaze-medium --out "$out" --init-from experts/ant --steps 1000000 \
      --minutes "$minutes" --no-progress "$@"
  fi
  steps=$(python -c "import json; print(json.load(open('$out/status.json'))['steps_done'])")
  mkdir -p "$out-snap/$steps"
  cp "$out/config.json" "$out/weights.safetensors" "$out/status.json" "$out/metrics.csv" "$out-snap/$steps/"
done
