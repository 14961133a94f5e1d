#!/usr/bin/env bash
# The measurements quoted in the issues' closing notes, in one go, on a quiet machine.
# Writes runs/bench-*.json and runs/eval-*.json. About 20 minutes, plus --soak (10 more).
set -euo pipefail
cd "$(dirname "$0")/.."
A=.venv/bin/appliance
DATA=${DATA:-runs/dataset-h2}      # the shipped model's dataset (make model)
mkdir -p runs
.venv/bin/python bench/render_cost.py | tee runs/bench-render.txt
$A bench pipeline --duration 20 --out runs/bench-pipeline.json
if [[ -x .venv-train/bin/appliance ]]; then
  .venv-train/bin/appliance bench detector --data $DATA --clip --out runs/bench-detector.json
else
  $A bench detector --data $DATA --clip --out runs/bench-detector.json
fi
# the guided stage's levers side by side, with the published 3D (stock predict() from the train venv)
PY=.venv/bin/python; [[ -x .venv-train/bin/python ]] && PY=.venv-train/bin/python
$PY bench/guided_levers.py --seeds 0 1 2 --out runs/bench-guided-levers.json
$A eval detector --data $DATA --limit 150 --out runs/eval-detector.json
$A eval detector --data $DATA --limit 150 --no-refine --out runs/eval-detector-no-refine.json
$A eval reconstruction --detector model --frames 30 --out runs/eval-reconstruction-model.json
$A eval reconstruction --detector model --frames 30 --perturb-deg 0.2 --perturb-mm 0.3 \
   --out runs/eval-reconstruction-model-perturbed.json
$A eval reconstruction -c config/box-10cam.toml --detector model --frames 30 \
   --out runs/eval-reconstruction-model-10.json
.venv/bin/python bench/detect_modes.py --frames 300 --out runs/detect-modes-5.json \
   --modes "staggered 4 160x224 input 192x256,staggered 4 input 192x256 pose windows never"
$A eval reconstruction --detector oracle --noise-px 1.0 --frames 30 --perturb-deg 0.2 --perturb-mm 0.3 \
   --out runs/eval-reconstruction-oracle-perturbed.json
if [[ "${1:-}" == "--soak" ]]; then
  $A bench pipeline -c config/box-10cam.toml --duration 600 --out runs/bench-soak.json
fi
