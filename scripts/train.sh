#!/usr/bin/env bash
# The main job on a fresh machine: set up the venv, train the rotation task with the `quick`
# preset (counterfactual credit), writing TensorBoard logs, a checkpoint and an evaluation
# summary under runs/rotation/. Extra args go to the recipe, e.g. `--n-agents 30 --seed 1`.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/venv.sh
"$VENV/bin/python" -m pip install -q -e .
"$VENV/bin/python" recipes/rotation.py quick "$@"
echo "TensorBoard: $VENV/bin/tensorboard --logdir runs   (then open http://localhost:6006)"
