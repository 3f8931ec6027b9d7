#!/usr/bin/env bash
# Evaluate every snapshot chain-robust.sh has written (and the shipped expert once), from the repo
# root: eval-snapshots.sh NAME... ; loops until each NAME's chain has stopped (no train process).
set -uo pipefail
shopt -s nullglob
ev() {  # ev EXPERT OUT
  [[ -e $2 ]] || tdsg expert eval --expert "$1" --env antmaze-medium --episodes 20 --speed-episodes 4 \
    --suite-episodes 10 --fall-steps 30000 --seed 3 --out "$2" > "${2%.json}.log" 2>&1
}
ev experts/ant /work/experts/ant-eval.json
while :; do
  for name in "$@"; do
    for snap in /work/experts/$name-snap/*/; do ev "$snap" "${snap%/}/eval.json"; done
  done
  pgrep -f "chain-robust.sh" > /dev/null || break
  sleep 60
done
