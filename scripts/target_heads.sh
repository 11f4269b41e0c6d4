#!/usr/bin/env bash
# Train the four target-to-latent heads (MLP / shortcut, with and without z_t) of a shipped world
# model and evaluate each beside goal-cloud planning and Random on the same start-goal lists (the
# paper's Table 4). Usage: [MODEL=point-delta-jepa] scripts/target_heads.sh SCENE [WORK_DIR]
# (MODEL: the shipped checkpoints/SCENE-MODEL-cpu.json, default point-lewm). The paper's protocol:
# SEEDS=10 PER_SEED=50.
#
# EPISODES (encoded episodes, default 100), SEEDS (default 3), PER_SEED (episodes per seed,
# default 10) and WORKERS (evaluation processes, default 2) size the run; docs/results.md says which sizes the reported numbers used. The heads
# share one latent cache, so the dataset is encoded once; every step resumes after a kill.
set -euo pipefail
scene=${1:?usage: scripts/target_heads.sh cube|tworoom [WORK_DIR]}
work=${2:-work}
model=${MODEL:-point-lewm}
ckpt=checkpoints/$scene-$model-cpu.json
data="$work/data/$scene" runs="$work/goal/$scene-$model"
seeds=${SEEDS:-3} per_seed=${PER_SEED:-10} workers=${WORKERS:-2}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
for head in mlp shortcut; do
  for z in "" "--use-z"; do
    name=$head${z:+-z}
    # --resume continues a killed run, starts one with no trainer state, and skips a finished one.
    pcjepa train-goal --ckpt "$ckpt" --data "$data" --out "$runs/$name" --head $head $z \
        --episodes "${EPISODES:-100}" --cache "$runs/latents" --resume
    pcjepa eval --ckpt "$ckpt" --data "$data" --goal target --goal-ckpt "$runs/$name/head.json" \
        --seeds "$seeds" --episodes "$per_seed" --workers "$workers" --out "$work/eval/$scene-$model-target-$name"
  done
done
pcjepa eval --ckpt "$ckpt" --data "$data" --seeds "$seeds" --episodes "$per_seed" --workers "$workers" \
    --out "$work/eval/$scene-$model-goal-cloud-${seeds}x$per_seed"
pcjepa eval --policy random --data "$data" --seeds "$seeds" --episodes "$per_seed" --workers "$workers" \
    --out "$work/eval/$scene-random-${seeds}x$per_seed"
for head in mlp mlp-z shortcut shortcut-z; do
  pcjepa compare "$work/eval/$scene-$model-target-$head" "$work/eval/$scene-$model-goal-cloud-${seeds}x$per_seed"
done
