#!/usr/bin/env bash
# Train the paper preset of Point-LeWM (a 192-wide, 12-deep encoder over 256 tokens, batch 128
# independent windows, 1,024 SIGReg projections) on a CUDA machine for a fixed number of steps, and
# measure what its latent holds on frames it never trained on: the encoder-recipe experiment at the
# paper's model size (docs/experiments/pusht-encoder-recipe.md).
#
#   bash scripts/paper_preset.sh [SCENE] [WORK_DIR]      # default pusht, runs/paper-SCENE
#
# STEPS (optimiser steps, one cosine schedule; default 1500), EPISODES (training collection,
# default 1000), PROBE_EPISODES (held-out probe collection, default 200), WORKERS (collection processes, default: every core), DEVICE (default cuda) and
# PRESET (default paper; cpu runs the same steps on the small model) size the run. Everything is
# generated here from seeds: the collections are `pcjepa collect SCENE --seed 0` (the shipped
# models' data) and `--seed 7` (the probe frames of docs/results.md), so no recorded file travels.
# Every step resumes after a kill; the probe curve is in WORK_DIR/run/log.jsonl (probe_* columns,
# every epoch's end, on the training collection) and the held-out probe in WORK_DIR/probe.
set -euo pipefail
scene=${1:-pusht}
work=${2:-runs/paper-$scene}
steps=${STEPS:-1500} episodes=${EPISODES:-1000} probe_episodes=${PROBE_EPISODES:-200} workers=${WORKERS:-$(nproc)}
device=${DEVICE:-cuda} preset=${PRESET:-paper}
pcjepa collect "$scene" --episodes "$episodes" --seed 0 --workers "$workers" --out "$work/data"
pcjepa collect "$scene" --episodes "$probe_episodes" --seed 7 --workers "$workers" --out "$work/probe-data"
# Ten epochs of STEPS/10 steps: the schedule ends at STEPS and the latent is probed ten times on
# the way. --resume starts a run with no trainer state and continues a killed one.
pcjepa train --model point-lewm --preset "$preset" --data "$work/data" --out "$work/run" --resume \
    --device "$device" --epochs 10 --steps-per-epoch $(( (steps + 9) / 10 )) \
    --monitor-pairs 0 --monitor-probe 3000
pcjepa probe --ckpt "$work/run/model.json" --data "$work/probe-data" --every 40 --device "$device" \
    --out "$work/probe"
