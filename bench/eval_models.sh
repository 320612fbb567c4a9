#!/usr/bin/env bash
# End to end on make dataset's test split with the trained models (make train):
# export both, COCO AP per category, estimate-eval at w3 = 1 and w3 = 0 (the baseline
# beside them), and the frame-to-masks latency. Figures go to runs/eval/ and stdout.
#   bash bench/eval_models.sh [DATASET]
set -euo pipefail
cd "$(dirname "$0")/.."
D=${1:-data/default}
F=.venv/bin/funcbin
mkdir -p runs/eval
time $F export --checkpoint runs/train/last.pt --out runs/export/model.pt --dataset "$D"
time $F export --checkpoint runs/train_objects/last.pt --out runs/export/objects.pt --dataset "$D"
$F evaluate --model runs/export/model.pt --dataset "$D" --split test --json runs/eval/functions_test.json
$F evaluate --model runs/export/objects.pt --dataset "$D" --split test --json runs/eval/objects_test.json
time $F estimate-eval --model runs/export/model.pt --objects-model runs/export/objects.pt --dataset "$D" \
  --split test --config configs/estimator/paper.yaml --out runs/eval/estimate_w3_1
time $F estimate-eval --model runs/export/model.pt --objects-model runs/export/objects.pt --dataset "$D" \
  --split test --out runs/eval/estimate_w3_0
