#!/usr/bin/env bash
# Score a model on simulated scenes never used in training (other seeds, other scanner poses).
#   bash scripts/evaluate_default_model.sh [MODEL] [WORKDIR] [FIRST_SEED] [MIX]
# Prints the evaluate table and writes WORKDIR/metrics-*.{md,csv,json}, then again with the
# real cracks' widths and lengths taken from the simulator (WORKDIR/true-widths-*). The sixteen
# scenes are seeds FIRST_SEED to FIRST_SEED + 15 (default 201-216); 301 and 401 give a second
# and a third set of the same kinds and poses. MIX "poses" (the default) is that mix of cliffs
# and tunnels from one or two scanner poses; "spacing" replaces the last four by scans at about
# 1.5 times the preset's point spacing (the model card's set, seeds 501-516); "built" is
# concrete and masonry walls and linings and rock with mineral veins, at 2.5-10 mm spacing,
# 0.5-2 mm range noise and intensity in scanner units (the model card's second set, 601-616).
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
  built) specs="0:cliff:1:0.004:concrete:random:0:0.001 1:cliff:1:0.003:masonry:random:0:0.0008
    2:tunnel:1:0.006:concrete:random:0:0.0015 3:cliff:2:0.008:concrete:random:0:0.001
    4:cliff:1:0.0025:concrete:random:0:0.0005 5:tunnel:2:0.01:masonry:random:0:0.002
    6:cliff:1:0.005:rock:random:4:0.002 7:tunnel:1:0.008:rock:random:4:0.0015
    8:cliff:1:0.004:masonry:random:0:0.001 9:cliff:2:0.006:concrete:random:0:0.0012
    10:cliff:1:0.0035:rock:random:4:0.001 11:tunnel:1:0.004:concrete:random:0:0.001
    12:cliff:1:0.007:concrete:random:0:0.001 13:tunnel:1:0.005:masonry:random:0:0.001
    14:cliff:1:0.0045:rock:random:4:0.0015 15:cliff:2:0.003:concrete:random:0:0.0007" ;;
  *) echo "MIX must be poses, spacing or built, got $mix" >&2; exit 2 ;;
esac
scans=()
for spec in $specs; do
  IFS=: read -r offset kind nscans spacing material units veins noise <<< "$spec"
  seed=$((first + offset))
  scan="$work/test_${seed}.ply"
  extra=()
  [ -n "$spacing" ] && extra+=(--spacing "$spacing")
  [ -n "$material" ] && extra+=(--material "$material" --intensity-units "$units" \
    --veins "$veins" --range-noise "$noise")
  [ -f "$scan" ] || pointcrack3d synth "$scan" --preset train --seed "$seed" --kind "$kind" \
    --scans "$nscans" "${extra[@]}"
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
