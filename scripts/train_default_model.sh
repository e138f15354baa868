#!/usr/bin/env bash
# Re-create the shipped default model from simulated scans (about 1.5 hours on 2 CPU cores).
#   bash scripts/train_default_model.sh [WORKDIR]
# 1. train: 10 epochs on 24 simulated scans with pointcrack3d/data/default_model.yaml (colour
#    and intensity scaled per scan, so any scanner's units give the same features):
#    - twelve rock scans of the "train" preset, seeds 11-22 (cliffs and tunnels, one or two
#      scanner poses);
#    - twelve more, seeds 31-42: concrete and masonry walls and tunnel linings (cracks as
#      shallow rough damaged zones with a narrow open core; paint, stains, bug holes, mortar
#      joints) and rock with mineral veins, at point spacings of 2.5-10 mm, range noise of
#      0.5-2 mm and intensity in scanner units (0..1, counts with an offset, 0..65535, dB).
# 2. calibrate: the detection values chosen on 14 whole scans of their own: rock seeds
#    101-108 (as the twelve) and seeds 131-136 (as the twelve more), at 2048 points per tile.
# The scenes used to score the model (scripts/evaluate_default_model.sh) use other seeds.
# The model is never trained or calibrated on real scans.
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-runs/default_model}"
mkdir -p "$work"

synth() {  # synth PREFIX SEED:KIND:SCANS[:SPACING:MATERIAL:UNITS:VEINS:NOISE] ...: simulate
  local prefix="$1" spec seed kind nscans spacing material units veins noise extra
  shift
  for spec in "$@"; do
    IFS=: read -r seed kind nscans spacing material units veins noise <<< "$spec"
    extra=()
    [ -n "$spacing" ] && extra+=(--spacing "$spacing")
    [ -n "$material" ] && extra+=(--material "$material" --intensity-units "$units" \
      --veins "$veins" --range-noise "$noise")
    [ -f "${prefix}_$seed.ply" ] || pointcrack3d synth "${prefix}_$seed.ply" --preset train \
      --seed "$seed" --kind "$kind" --scans "$nscans" "${extra[@]}" > /dev/null
    echo "${prefix}_$seed.ply"
  done
}

mapfile -t scans < <(synth "$work/train" 11:cliff:1 12:cliff:1 13:tunnel:1 14:cliff:1 \
  15:cliff:2 16:tunnel:2 17:tunnel:1 18:cliff:1 19:tunnel:2 20:tunnel:1 21:cliff:1 22:cliff:2 \
  31:cliff:1:0.004:concrete:random:0:0.001 32:cliff:1:0.003:masonry:random:0:0.0008 \
  33:tunnel:1:0.006:concrete:random:0:0.0015 34:cliff:2:0.008:concrete:random:0:0.001 \
  35:cliff:1:0.0025:concrete:random:0:0.0005 36:tunnel:2:0.01:masonry:random:0:0.002 \
  37:cliff:1:0.005:rock:random:4:0.002 38:tunnel:1:0.008:rock:random:4:0.0015 \
  39:cliff:1:0.004:masonry:random:0:0.001 40:cliff:2:0.006:concrete:random:0:0.0012 \
  41:cliff:1:0.0035:rock:random:4:0.001 42:tunnel:1:0.004:concrete:random:0:0.001)
mapfile -t held_out < <(synth "$work/cal" 101:cliff:1 102:cliff:2 103:tunnel:1 104:tunnel:2 \
  105:cliff:2 106:tunnel:1 107:tunnel:2 108:cliff:1 \
  131:cliff:1:0.004:concrete:random:0:0.001 132:cliff:1:0.006:masonry:random:0:0.001 \
  133:tunnel:1:0.005:concrete:random:0:0.0015 134:cliff:1:0.0035:rock:random:4:0.0015 \
  135:cliff:2:0.008:concrete:random:0:0.0008 136:cliff:1:0.003:concrete:random:0:0.0006)

pointcrack3d train "${scans[@]}" -o "$work/run" \
  --config pointcrack3d/data/default_model.yaml --no-progress
pointcrack3d calibrate "${held_out[@]}" --model "$work/run/model.safetensors" \
  --tile-points 2048 -o pointcrack3d/data/default_model.safetensors --overwrite
echo "default model: pointcrack3d/data/default_model.safetensors"
