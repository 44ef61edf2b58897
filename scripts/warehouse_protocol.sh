#!/usr/bin/env bash
# The warehouse table of docs/planning.md from nothing: 20 demonstrator episodes with 20% random actions,
# a cpu-preset model with an LSTM transition trained for a fixed number of steps, then
# scripts/evaluate_warehouse.py (random, demonstrator, active inference at H = 10, 25, 55 and
# rho = 1e-4, 1e3, 1e6).
# usage: scripts/warehouse_protocol.sh OUT [TRAIN_STEPS]   (OUT must not exist; steps: 1350)
set -euo pipefail
out=${1:?usage: scripts/warehouse_protocol.sh OUT [TRAIN_STEPS]}
steps=${2:-1350}
if [ -e "$out" ]; then echo "$out exists: name a new folder" >&2; exit 2; fi
out=$(realpath -m "$out")
cd "$(dirname "$0")/.."
[ -x .venv/bin/testbed ] || bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/testbed generate testbed/WarehouseDiscrete-v0 --episodes 20 --policy expert \
  --noise 0.2 --seed 0 --obs-mode pixels --out "$out/data"
.venv/bin/testbed train testbed/WarehouseDiscrete-v0 --data "$out/data" --out "$out/run" \
  --preset cpu --recurrent-size 64 --steps "$steps" --seed 0
.venv/bin/python scripts/evaluate_warehouse.py "$out/run" --horizons 10,25,55 --samples 2 \
  --rho 1e-4,1e3,1e6 --out "$out/warehouse-eval.json"
