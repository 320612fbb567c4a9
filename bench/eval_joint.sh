#!/usr/bin/env bash
# End to end on make dataset's test split with the joint model (configs/train/cpu_joint.yaml,
# trained into runs/train_joint): export, COCO AP per category (function regions and the
# whole part), estimate-eval at w3 = 1 and w3 = 0 with the baseline beside them (whole parts
# from the same model), and the frame-to-masks latency. Figures go to runs/eval_joint/.
#   bash bench/eval_joint.sh [DATASET]
set -euo pipefail
cd "$(dirname "$0")/.."
D=${1:-data/default}
F=.venv/bin/funcbin
mkdir -p runs/eval_joint
time $F export --checkpoint runs/train_joint/last.pt --out runs/export/joint.pt --dataset "$D"
$F evaluate --model runs/export/joint.pt --dataset "$D" --split test --json runs/eval_joint/coco_test.json
time $F estimate-eval --model runs/export/joint.pt --dataset "$D" --split test \
  --config configs/estimator/paper.yaml --out runs/eval_joint/estimate_w3_1
time $F estimate-eval --model runs/export/joint.pt --dataset "$D" --split test \
  --out runs/eval_joint/estimate_w3_0
.venv/bin/python bench/bench_infer.py --checkpoint runs/train_joint/last.pt --height 480 --width 640 \
  --min-size 480 --max-size 640 --score-threshold 0.5 --threads 2
