#!/bin/bash
# The deployed loop's figures in the README (issue 14 item 5), in one call:
#   benchmarks/ros_loop_all.sh RUN [OLD_TREE]
# RUN: a cpu-preset run (pointmaze-giant in the README); OLD_TREE: an older checkout to compare
# with (`git archive 280ad71 | tar -x -C OLD_TREE`); it must be able to load RUN.
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:?usage: benchmarks/ros_loop_all.sh RUN [OLD_TREE]}
OLD=${2:-}
PY=${PYTHON:-.venv/bin/python}
echo "== $(git rev-parse --short HEAD): separate vs composed, interleaved, 5 each"; date
$PY benchmarks/ros_loop.py --run "$RUN" --compare-layouts --repeats 5
echo "== this tree alone (--preset cpu --env pointmaze-giant), 5 trials"; date
$PY benchmarks/ros_loop.py --preset cpu --env pointmaze-giant --trials 5
if [ -n "$OLD" ]; then
  echo "== $OLD vs this tree, interleaved, 3 each"; date
  $PY benchmarks/ros_loop.py --run "$RUN" --compare "$OLD" --repeats 3
fi
echo "== one busy process holding one core: separate vs composed, 3 each"; date
$PY -c "import time; t = time.time()
while time.time() - t < 600: pass" &
BUSY=$!
trap 'kill $BUSY 2>/dev/null || true' EXIT
$PY benchmarks/ros_loop.py --run "$RUN" --compare-layouts --repeats 3
date
