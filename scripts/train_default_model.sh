#!/usr/bin/env bash
# Re-create the shipped default model from simulated scans (about 35 minutes on 2 CPU cores).
#   bash scripts/train_default_model.sh [WORKDIR]
# Training scans: synthetic "train" preset, seeds 11, 12, 14 (cliffs, one scanner pose), 13
# (tunnel), 15 (cliff merged from two poses) and 16 (tunnel, two poses). The scenes used to
# score the model (README) use other seeds and scanner poses.
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-runs/default_model}"
mkdir -p "$work"
scans=()
for spec in 11:cliff:1 12:cliff:1 13:tunnel:1 14:cliff:1 15:cliff:2 16:tunnel:2; do
  IFS=: read -r seed kind nscans <<< "$spec"
  scan="$work/train_$seed.ply"
  [ -f "$scan" ] || pointcrack3d synth "$scan" --preset train --seed "$seed" --kind "$kind" \
    --scans "$nscans"
  scans+=("$scan")
done
pointcrack3d train "${scans[@]}" -o "$work/run" \
  --config pointcrack3d/data/default_model.yaml --no-progress
cp "$work/run/model.safetensors" pointcrack3d/data/default_model.safetensors
echo "default model: pointcrack3d/data/default_model.safetensors"
