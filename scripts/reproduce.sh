#!/usr/bin/env bash
# Rebuild a shipped model from nothing: collect its dataset, train, and evaluate it beside Random
# on the paper's protocol (10 seeds × 50 episodes). Usage: scripts/reproduce.sh SCENE [WORK_DIR]
#
# The commands and seeds are the ones the checkpoints in checkpoints/ were made with; the card of
# each checkpoint records its training step and planning signals. Two cores take about 2 hours to
# train a model (two models were trained side by side, one thread each) and 15-30 minutes to
# evaluate it.
set -euo pipefail
scene=${1:?usage: scripts/reproduce.sh tworoom|cube [WORK_DIR]}
work=${2:-work}
case "$scene" in
  tworoom) episodes=2000 ;;
  cube) episodes=400 ;;
  *) echo "no shipped model for scene $scene" >&2; exit 2 ;;
esac
data="$work/data/$scene" run="$work/runs/$scene-point-lewm"
pcjepa collect "$scene" --episodes "$episodes" --seed 0 --out "$data"
# --resume continues a killed run; the first call starts it.
resume=""; [ -f "$run/trainer.pt" ] && resume="--resume"
OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} pcjepa train --model point-lewm --data "$data" --out "$run" \
    --preset cpu --epochs 10 --steps-per-epoch 200 --schedule-epochs 20 --seed 0 $resume
pcjepa eval --ckpt "$run/best.json" --data "$data" --workers 2 --out "$work/eval/$scene-point-lewm"
pcjepa eval --policy random --data "$data" --workers 2 --out "$work/eval/$scene-random"
