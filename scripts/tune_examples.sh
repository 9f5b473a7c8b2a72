#!/bin/sh
# A tune of each example law's gains (issue 17, item 7): the generic search over the gains'
# declared ranges (TPE, then CMA-ES near the best) on scenario 2 of the paper (225 g at 7.5 G),
# on the direct loop. Usage: scripts/tune_examples.sh [OUT_DIR] [TRIALS] [WORKERS]
set -eu
here=$(cd "$(dirname "$0")/.." && pwd)
out=${1:-out/tune-examples}
trials=${2:-120}
workers=${3:-2}
py=${PYTHON:-python}
# the super-twisting plugin without installing it: its source folder on the path (what
# `pip install examples/plugin_super_twisting` gives, with the entry point `super_twisting`)
export PYTHONPATH="$here${PYTHONPATH:+:$PYTHONPATH}:$here/examples/plugin_super_twisting/src"
cd "$here"
"$py" -m hil tune --controller examples/laws/computed_torque.py:ComputedTorque \
    --trials "$trials" --workers "$workers" --out "$out/computed_torque" --no-progress
"$py" -m hil tune --controller hil_super_twisting:SuperTwisting \
    --trials "$trials" --workers "$workers" --out "$out/super_twisting" --no-progress
