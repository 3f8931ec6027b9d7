#!/usr/bin/env bash
# The confirmation of a warm start against experts/ant, from the repo root: confirm.sh EXPERT OUTDIR
# Falls over 100,000 steps of collection driving at --noise 0.2 and 1.0 (evaluation seed 4, not
# the seed 3 the snapshots were picked by) and the antmaze-large suite, 20 episodes a task; the
# two experts run side by side, one per core.
set -euo pipefail
new=$1 out=$2
mkdir -p "$out"
run() {  # run EXPERT NAME
  for noise in 0.2 1.0; do
    tdsg expert eval --expert "$1" --env antmaze-medium --episodes 20 --speed-episodes 4 --suite-episodes 0 \
      --fall-steps 100000 --noise $noise --seed 4 --out "$out/$2-medium-falls-n$noise.json" > /dev/null
  done
  tdsg expert eval --expert "$1" --env antmaze-large --episodes 20 --speed-episodes 4 --suite-episodes 20 \
    --seed 4 --out "$out/$2-large-suite.json" > /dev/null
}
run experts/ant shipped & run "$new" new & wait
echo "wrote $out"
