#!/usr/bin/env bash
# Issue 28, ninth session: large seed 1 (TDSG, HIQL) and GCBC on large (seeds 0, 1), each snapshot evaluated.
set -u
cd /work/jobs
export PYTHONPATH=/work/jobs
PY=/work/main/.venv/bin/python
L=/work/runs/s9
while pgrep -f "tdsg collect --env antmaze-large" >/dev/null; do sleep 20; done
[ -f /work/data/al-n1.0.npz ] || /work/main/.venv/bin/tdsg bag convert /work/data/al-n1.0.bag --out /work/data/al-n1.0.npz > $L/convert-large.log 2>&1
J="$PY -m tdsg_learning.experiments.job train-job --dataset /work/data/al-n1.0.npz --env antmaze-large --preset cpu --threads 1 --no-time-budget --no-progress"
EV="$PY /work/main/benchmarks/antmaze_equal_compute.py --out $L/eval"
lane1() {
  export ROS_DOMAIN_ID=93
  $J --seed 1 --method tdsg --out $L/large-tdsg-seed1 --snapshots 3 --snapshot-every 10000 \
    --set psi_steps=60000 --set vae_steps=25000 --set rl_steps=40000 \
    --set low_inputs='"ego_subgoal"' --set high_cap_at_goal=true > $L/large-tdsg-seed1.log 2>&1
  $EV --job large-tdsg-seed1=$L/large-tdsg-seed1@105000,115000,125000 > $L/eval-large-tdsg-seed1.log 2>&1
  $J --seed 0 --method gcbc --out $L/large-gcbc --snapshots 3 --snapshot-every 58550 \
    --set steps=505420 --set ego_inputs=true > $L/large-gcbc.log 2>&1
  $EV --job large-gcbc=$L/large-gcbc@409850,468400,505420 > $L/eval-large-gcbc.log 2>&1
}
lane2() {
  export ROS_DOMAIN_ID=94
  $J --seed 1 --method hiql --out $L/large-hiql-seed1 --snapshots 3 --snapshot-every 7818 \
    --set steps=67490 --set ego_low_level=true > $L/large-hiql-seed1.log 2>&1
  $EV --job large-hiql-seed1=$L/large-hiql-seed1@54726,62544,67490 > $L/eval-large-hiql-seed1.log 2>&1
  $J --seed 1 --method gcbc --out $L/large-gcbc-seed1 --snapshots 3 --snapshot-every 58550 \
    --set steps=505420 --set ego_inputs=true > $L/large-gcbc-seed1.log 2>&1
  $EV --job large-gcbc-seed1=$L/large-gcbc-seed1@409850,468400,505420 > $L/eval-large-gcbc-seed1.log 2>&1
}
lane1 & lane2 & wait
echo chain done
