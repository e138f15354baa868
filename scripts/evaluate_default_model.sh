#!/usr/bin/env bash
# Score a model on simulated scenes never used in training (other seeds, other scanner poses).
#   bash scripts/evaluate_default_model.sh [MODEL] [WORKDIR]
# Prints the evaluate table and writes WORKDIR/metrics-*.{md,csv,json}.
set -euo pipefail
cd "$(dirname "$0")/.."
model="${1:-pointcrack3d/data/default_model.safetensors}"
work="${2:-runs/evaluate}"
mkdir -p "$work"
scans=()
for spec in 201:cliff:1 202:cliff:2 203:tunnel:1 204:cliff:1 205:cliff:2 206:tunnel:1 207:tunnel:2 \
  208:cliff:1 209:cliff:2 210:tunnel:1 211:tunnel:2 212:cliff:1 213:cliff:2 214:tunnel:1 \
  215:tunnel:2 216:cliff:1; do
  IFS=: read -r seed kind nscans <<< "$spec"
  scan="$work/test_${seed}.ply"
  [ -f "$scan" ] || pointcrack3d synth "$scan" --preset train --seed "$seed" --kind "$kind" \
    --scans "$nscans"
  scans+=("$scan")
done
pointcrack3d detect "${scans[@]}" -o "$work/detect" --model "$model" --overwrite --no-progress
outs=()
for scan in "${scans[@]}"; do outs+=("$work/detect/$(basename "${scan%.ply}").cracks.ply"); done
pointcrack3d evaluate "${outs[@]}" -o "$work/metrics" --overwrite
