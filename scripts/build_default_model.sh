#!/usr/bin/env bash
# Rebuild the embedded default model from synthetic training renders (no real images, no LM-O):
#   models/effnet-lite2-va  a VA on effnet-lite2's layers 0-2 (strides 4, 8, 16), 120-d, float32;
#   models/default          the same with its backbone graph quantised to int8 (posebank quantize), and its
#                           confidence calibration (python -m model_export.calibrate).
# On this project's 2-core machine: data build ~6 min (once; cached under cache/), training 1.5-9 min (94 s idle, up to 9 min with other jobs),
# quantisation ~30 s. Training and quantisation are seeded. Usage:
#   bash scripts/build_default_model.sh [MODELS_DIR]     (default: models; run files go to runs/default-model)
set -euo pipefail
cd "$(dirname "$0")/.."
models=${1:-models}
runs=runs/default-model
py=.venv/bin/python
data=$($py -c "from model_export.data import DataConfig, build_dataset; print(build_dataset(DataConfig(), 'cache', 'effnet-lite2'))")
$py -m model_export.pca_init --data "$data" --dim 120 --layers 0,1,2 --out "$runs/pca120-l012.pt"
.venv/bin/posebank train --backbone effnet-lite2 --aggregator va --layers 0,1,2 --dim 120 \
    --init "$runs/pca120-l012.pt" --lr 1e-4 --epochs 6 --objects 64 --val-objects 4 --queries-per-object 40 \
    --anchor-weight 10 --objects-per-batch 1 --no-progress --out "$runs/train" --export "$models/effnet-lite2-va"
.venv/bin/posebank quantize "$models/effnet-lite2-va" --out "$models/default" --name effnet-lite2-va-int8
# The confidence calibration (manifest "confidence"): fitted on heavily occluded synthetic renders of the split's
# validation objects and 3 groups of 4 training objects (~35 min here, most of it building their banks once; cached
# under cache/synthetic), then "confidence_without_pairs" (banks without cell points) from the same answers; both
# through calibrate's default hidden layer (--hidden-units 4).
$py -m model_export.calibrate --model "$models/default" --queries 60 --training-groups 3 --occlusion heavy \
    --samples-out "$runs/calibration-samples.npz" --write
$py -m model_export.calibrate --model "$models/default" --samples-in "$runs/calibration-samples.npz" \
    --features score,object_gap,pose_gap,agreement,coverage,shift_cells,log_scale,median_gap,align_gain,log_object_gap,log_pose_gap,without_k \
    --block confidence_without_pairs --write
