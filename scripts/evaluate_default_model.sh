#!/usr/bin/env bash
# Score a model on simulated scenes never used in training (other seeds, other scanner poses).
#   bash scripts/evaluate_default_model.sh [MODEL] [WORKDIR] [FIRST_SEED]
# Prints the evaluate table and writes WORKDIR/metrics-*.{md,csv,json}, then again with the wide
# cracks judged by the simulator's widths (WORKDIR/true-widths-*). The sixteen scenes are
# seeds FIRST_SEED to FIRST_SEED + 15 (default 201-216, the test scans); 301 and 401 give a
# second and a third set of the same kinds and poses, 301-316 and 401-416.
set -euo pipefail
cd "$(dirname "$0")/.."
model="${1:-pointcrack3d/data/default_model.safetensors}"
work="${2:-runs/evaluate}"
first="${3:-201}"
mkdir -p "$work"
scans=()
for spec in 0:cliff:1 1:cliff:2 2:tunnel:1 3:cliff:1 4:cliff:2 5:tunnel:1 6:tunnel:2 7:cliff:1 \
  8:cliff:2 9:tunnel:1 10:tunnel:2 11:cliff:1 12:cliff:2 13:tunnel:1 14:tunnel:2 15:cliff:1; do
  IFS=: read -r offset kind nscans <<< "$spec"
  seed=$((first + offset))
  scan="$work/test_${seed}.ply"
  [ -f "$scan" ] || pointcrack3d synth "$scan" --preset train --seed "$seed" --kind "$kind" \
    --scans "$nscans"
  scans+=("$scan")
done
pointcrack3d detect "${scans[@]}" -o "$work/detect" --model "$model" --overwrite --no-progress
outs=()
tables=()
for scan in "${scans[@]}"; do
  outs+=("$work/detect/$(basename "${scan%.ply}").cracks.ply")
  tables+=("${scan%.ply}.truth.cracks.csv")
done
pointcrack3d evaluate "${outs[@]}" -o "$work/metrics" --overwrite
pointcrack3d evaluate "${outs[@]}" --true-widths "${tables[@]}" -o "$work/true-widths" --overwrite
echo "model card: python scripts/model_card.py $work [the other sets' workdirs]"
