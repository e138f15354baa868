#!/usr/bin/env bash
# Re-create the shipped default model from simulated scans (about 20-30 minutes on 2 CPU cores).
#   bash scripts/train_default_model.sh [WORKDIR]
# Training scans: synthetic "train" preset, seeds 11, 12, 14 (cliffs) and 13 (tunnel). The
# scenes used to score the model (README) use other seeds and scanner poses.
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-runs/default_model}"
mkdir -p "$work"
for spec in 11:cliff 12:cliff 13:tunnel 14:cliff; do
  seed="${spec%%:*}"; kind="${spec##*:}"
  [ -f "$work/train_$seed.ply" ] || \
    pointcrack3d synth "$work/train_$seed.ply" --preset train --seed "$seed" --kind "$kind"
done
pointcrack3d train "$work"/train_1[1-4].ply -o "$work/run" \
  --config pointcrack3d/data/default_model.yaml --no-progress
cp "$work/run/model.safetensors" pointcrack3d/data/default_model.safetensors
echo "default model: pointcrack3d/data/default_model.safetensors"
