#!/usr/bin/env bash
# Re-create the shipped rock model (`--model rock`, the default model until 2026-12-18) from
# simulated rock scans (about 3 hours on 2 CPU cores).
#   bash scripts/train_rock_model.sh [WORKDIR]
# 1. train: 10 epochs on twelve scans of the synthetic "train" preset, with
#    pointcrack3d/data/rock_model.yaml: seeds 11, 12, 14, 18 and 21 (cliffs, one scanner
#    pose), 15 and 22 (cliffs merged from two poses), 13, 17 and 20 (tunnels, one pose), 16 and
#    19 (tunnels, two poses).
# 2. calibrate: Δ_H, Δ_r, Δ_n, Δ_S, Δ_p and the trace splitting angle chosen on
#    24 whole scans of their own, seeds 101-124 (cliffs and tunnels, one or two scanner poses,
#    113-124 repeating the kinds and poses of 101-112; 360 cracks), at 2048 points per tile.
# 3. fine-tune: one more epoch from that model at a quarter of the learning rate, on the twelve
#    scans and six more simulated at 1.6 times the preset's point spacing (seeds 61-66), which
#    sample more of their cracks sparsely.
# 4. calibrate the fine-tuned network as in 2.
# The scenes used to score the model (scripts/evaluate_default_model.sh) use other seeds.
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-runs/rock_model}"
mkdir -p "$work"

synth() {  # synth PREFIX SEED:KIND:SCANS[:SPACING] ...: simulate what is missing, print the paths
  local prefix="$1" spec seed kind nscans spacing
  shift
  for spec in "$@"; do
    IFS=: read -r seed kind nscans spacing <<< "$spec"
    [ -f "${prefix}_$seed.ply" ] || pointcrack3d synth "${prefix}_$seed.ply" --preset train \
      --seed "$seed" --kind "$kind" --scans "$nscans" ${spacing:+--spacing "$spacing"} > /dev/null
    echo "${prefix}_$seed.ply"
  done
}

mapfile -t scans < <(synth "$work/train" 11:cliff:1 12:cliff:1 13:tunnel:1 14:cliff:1 \
  15:cliff:2 16:tunnel:2 17:tunnel:1 18:cliff:1 19:tunnel:2 20:tunnel:1 21:cliff:1 22:cliff:2)
mapfile -t held_out < <(synth "$work/cal" 101:cliff:1 102:cliff:2 103:tunnel:1 104:tunnel:2 \
  105:cliff:2 106:tunnel:1 107:tunnel:2 108:cliff:1 109:cliff:2 110:tunnel:1 111:tunnel:2 \
  112:cliff:1 113:cliff:1 114:cliff:2 115:tunnel:1 116:tunnel:2 117:cliff:2 118:tunnel:1 \
  119:tunnel:2 120:cliff:1 121:cliff:2 122:tunnel:1 123:tunnel:2 124:cliff:1)

mapfile -t sparse < <(synth "$work/sparse" 61:cliff:1:0.0056 62:tunnel:1:0.0096 \
  63:cliff:2:0.0056 64:cliff:1:0.0056 65:tunnel:2:0.0096 66:cliff:1:0.0056)

pointcrack3d train "${scans[@]}" -o "$work/run" \
  --config pointcrack3d/data/rock_model.yaml --no-progress
pointcrack3d calibrate "${held_out[@]}" --model "$work/run/model.safetensors" \
  --tile-points 2048 -o "$work/base.safetensors" --overwrite
pointcrack3d train "${scans[@]}" "${sparse[@]}" -o "$work/finetune" \
  --init "$work/base.safetensors" --config pointcrack3d/data/rock_model.yaml \
  --set train.lr=0.0025 --set train.lr_step=10 --epochs 1 --seed 1 --no-progress
pointcrack3d calibrate "${held_out[@]}" --model "$work/finetune/model.safetensors" \
  --tile-points 2048 -o pointcrack3d/data/rock_model.safetensors --overwrite
echo "rock model: pointcrack3d/data/rock_model.safetensors"
