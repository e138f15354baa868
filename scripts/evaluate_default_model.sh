#!/usr/bin/env bash
# Score a model on simulated scenes never used in training (other seeds, other scanner poses).
#   bash scripts/evaluate_default_model.sh [MODEL] [WORKDIR] [FIRST_SEED] [MIX]
# Prints the evaluate table and writes WORKDIR/metrics-*.{md,csv,json}, then again with the
# real cracks' widths and lengths taken from the simulator (WORKDIR/true-widths-*). The sixteen
# scenes are seeds FIRST_SEED to FIRST_SEED + 15 (default 201-216); 301 and 401 give a second
# and a third set of the same kinds and poses. MIX "poses" (the default) is that mix of cliffs
# and tunnels from one or two scanner poses; "spacing" replaces the last four by scans at about
# 1.5 times the preset's point spacing (the model card's set, seeds 501-516).
set -euo pipefail
cd "$(dirname "$0")/.."
model="${1:-pointcrack3d/data/default_model.safetensors}"
work="${2:-runs/evaluate}"
first="${3:-201}"
mix="${4:-poses}"
mkdir -p "$work"
case "$mix" in
  poses) specs="0:cliff:1 1:cliff:2 2:tunnel:1 3:cliff:1 4:cliff:2 5:tunnel:1 6:tunnel:2 7:cliff:1
    8:cliff:2 9:tunnel:1 10:tunnel:2 11:cliff:1 12:cliff:2 13:tunnel:1 14:tunnel:2 15:cliff:1" ;;
  spacing) specs="0:cliff:1 1:tunnel:2 2:cliff:2 3:tunnel:1 4:cliff:1 5:tunnel:1 6:cliff:2
    7:tunnel:2 8:cliff:1 9:tunnel:1 10:cliff:2 11:tunnel:2 12:cliff:1:0.006 13:tunnel:1:0.009
    14:cliff:2:0.006 15:tunnel:2:0.009" ;;
  *) echo "MIX must be poses or spacing, got $mix" >&2; exit 2 ;;
esac
scans=()
for spec in $specs; do
  IFS=: read -r offset kind nscans spacing <<< "$spec"
  seed=$((first + offset))
  scan="$work/test_${seed}.ply"
  [ -f "$scan" ] || pointcrack3d synth "$scan" --preset train --seed "$seed" --kind "$kind" \
    --scans "$nscans" ${spacing:+--spacing "$spacing"}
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
