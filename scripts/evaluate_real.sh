#!/usr/bin/env bash
# Detect and score labelled real scans with a model, out of the box (no training on them).
#
#   bash scripts/evaluate_real.sh REALDIR WORKDIR [MODEL]
#
# REALDIR holds labelled scans (*.ply with a label field); MODEL defaults to the shipped
# model. Writes WORKDIR/detect/ (detect's outputs) and WORKDIR/metrics-NAME.{md,csv,json},
# which scripts/model_card.py --real WORKDIR reads.
set -euo pipefail
cd "$(dirname "$0")/.."
real="$1"
work="$2"
model="${3:-pointcrack3d/data/default_model.safetensors}"
mkdir -p "$work"
scans=("$real"/*.ply)
pointcrack3d detect "${scans[@]}" -o "$work/detect" --model "$model" --overwrite --no-progress
outs=()
for scan in "${scans[@]}"; do
  outs+=("$work/detect/$(basename "${scan%.ply}").cracks.ply")
done
pointcrack3d evaluate "${outs[@]}" -o "$work/metrics" --overwrite
