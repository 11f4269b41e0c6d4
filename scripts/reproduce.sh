#!/usr/bin/env bash
# Rebuild a shipped model from nothing: collect its dataset, train, and evaluate it beside Random
# on the paper's protocol. Usage: [MODEL=vox-wm|point-delta-jepa] scripts/reproduce.sh SCENE [WORK_DIR]
#
# The commands and seeds are the ones the checkpoints in checkpoints/ were made with (their cards
# record the training step and planning signals; docs/results.md the evaluation), and those of the
# models docs/results.md measures without shipping them (Reacher, Push-T, Point-Delta-JEPA, Cube
# Vox-WM). EPISODES sets the episodes per seed of the evaluation (the paper's 50 by default;
# docs/results.md says which count each shipped number used). On two CPU cores, with two runs side by side at one thread
# each, a training step takes about 10 s and a CEM solve about 6-12 s.
set -euo pipefail
scene=${1:?usage: [MODEL=vox-wm|point-delta-jepa] scripts/reproduce.sh tworoom|reacher|pusht|cube [WORK_DIR]}
work=${2:-work}
model=${MODEL:-point-lewm}
episodes_per_seed=${EPISODES:-50}
# The predictor stage: only the predictor trains, on the frozen encoder's cached latents
# (--frozen-encoder, docs/models.md); 32 validation pairs' open-loop error choose best.json.
predictor_stage="--frozen-encoder --batch-size 256 --lr 5e-4 --epochs 4 --steps-per-epoch 1000 --monitor-pairs 32 --monitor-episodes 0"
# Each stage starts (--init-from) from the previous stage's best.json, or its stage_from entry
# (model: the last step); the first from the first run's $first_stage_from.json. A stage may name
# its own --data (the last --data wins); extra_collect lists datasets to collect beside the first.
stages=() stage_from=() first_stage_from=best extra_collect=()
case "$model:$scene" in
  # Two-Room: the paper's 256 tokens and FPS from the first point, clips of 4 windows; 800 steps
  # of a 1,600-step schedule (the learning rate at half its peak), then the predictor stage from
  # the last step's model (the 128-token model before it tied steps 600 and 800 on 16 simulated
  # episodes, so none are run: the last step is taken).
  point-lewm:tworoom) episodes=2000 train="--tokens 256 --steps-per-epoch 200 --epochs 8 --max-steps 800 --windows-per-clip 4 --fps-start first --monitor-episodes 0 --seed 0"
    first_stage_from=model stages=("$predictor_stage --tokens 256 --seed 0") ;;
  point-lewm:cube) episodes=400 train="--epochs 3 --schedule-epochs 12 --monitor-episodes 8 --seed 0"
    stages=("$predictor_stage --seed 0") ;;
  # Reacher: 4,000 steps on clips of 8 windows (a third of a step's encoder work), the schedule
  # still at a quarter of its peak at the end; 8 simulated episodes per epoch choose best.json.
  # Then 1,500 more end to end at a lower rate, and the predictor stage.
  point-lewm:reacher) episodes=1000 train="--steps-per-epoch 500 --epochs 8 --schedule-epochs 12 --windows-per-clip 8 --monitor-episodes 8 --seed 0"
    stages=("--lr 1e-4 --steps-per-epoch 500 --epochs 3 --schedule-epochs 6 --windows-per-clip 8 --monitor-episodes 8 --seed 1"
            "$predictor_stage --seed 1") ;;
  # Push-T (the paper's 256 tokens): the whole 1,600-step schedule on clips of 4 windows, FPS from
  # the first point, and the predictor stage from its last step
  # (measured/pusht-point-lewm-cpu-256-tokens-1600-steps; the run stopped at step 800,
  # --max-steps 800, gave measured/pusht-point-lewm-cpu-256-tokens); then from the stage's
  # best.json 1,000 more steps end to end on a collection with mixed action noise
  # (measured/pusht-point-lewm-cpu-256-tokens-mixed-e2e), and the predictor stage again, on the
  # expert collection, from that run's last step.
  point-lewm:pusht) episodes=1000 train="--steps-per-epoch 200 --epochs 8 --windows-per-clip 4 --fps-start first --monitor-episodes 0 --seed 0"
    mixed="$work/data/pusht-mixed"
    extra_collect=("--episodes 800 --seed 1 --max-steps 150 --policy noise_max=0.6 --out $mixed")
    first_stage_from=model stage_from=(best model)
    stages=("$predictor_stage --seed 0"
            "--data $mixed --tokens 256 --steps-per-epoch 250 --epochs 4 --windows-per-clip 4 --fps-start first --monitor-episodes 0 --seed 0"
            "$predictor_stage --tokens 256 --seed 0") ;;
  # Point-Delta-JEPA (windows of 6): FPS from the first point, as the paper. Two-Room: the
  # Point-LeWM recipe (the paper's 256 tokens, 800 steps of a 1,600-step schedule on clips of 4
  # windows, then the predictor stage from the last step's model). The 128-token model before it
  # (measured/tworoom-point-delta-jepa-cpu-128-tokens) took 1,000 steps, best.json by 16 simulated
  # episodes per epoch.
  point-delta-jepa:tworoom) episodes=2000 train="--tokens 256 --steps-per-epoch 200 --epochs 8 --max-steps 800 --windows-per-clip 4 --fps-start first --monitor-episodes 0 --seed 0"
    first_stage_from=model stages=("$predictor_stage --tokens 256 --seed 0") ;;
  # Reacher: from scratch the action term cannot hold the latents apart on uniform random actions
  # (the earlier recipe, "--steps-per-epoch 400 --epochs 4 --schedule-epochs 8 --windows-per-clip 8
  # --monitor-episodes 8 --seed 0", collapsed; docs/results.md). So the run starts in the shipped
  # Point-LeWM's latent space (LEWM: its card; `scripts/reproduce.sh reacher` rebuilds it): 1,000
  # steps of a Point-Delta-JEPA predictor on that frozen encoder, then 400 steps end to end with
  # the action-reconstruction objective (the decoder starts fresh), then the predictor stage from
  # the last step.
  point-delta-jepa:reacher) episodes=1000
    train="--encoder-from ${LEWM:-checkpoints/reacher-point-lewm-cpu.json} --frozen-encoder --batch-size 256 --lr 5e-4 --epochs 1 --steps-per-epoch 1000 --monitor-pairs 32 --monitor-episodes 0 --seed 0"
    first_stage_from=model stage_from=(model)
    stages=("--lr 1e-4 --steps-per-epoch 100 --epochs 4 --windows-per-clip 8 --monitor-pairs 16 --monitor-episodes 0 --seed 0"
            "$predictor_stage --seed 0") ;;
  # Vox-WM: the predictor trains on cached grids; best.json is the lowest open-loop error on 4
  # validation pairs (a simulated check per epoch would cost more than the training).
  vox-wm:tworoom) episodes=2000 train="--epochs 3 --steps-per-epoch 2000 --monitor-pairs 4 --monitor-episodes 0" ;;
  vox-wm:reacher) episodes=1000 train="--epochs 4 --steps-per-epoch 2000 --monitor-pairs 4 --monitor-episodes 0" ;;
  vox-wm:pusht) episodes=1000 train="--epochs 3 --steps-per-epoch 2000 --monitor-pairs 4 --monitor-episodes 0" ;;
  vox-wm:cube) episodes=400 train="--epochs 3 --steps-per-epoch 2000 --monitor-pairs 4 --monitor-episodes 0" ;;
  *) echo "no shipped $model model for scene $scene" >&2; exit 2 ;;
esac
if [ "$model:$scene" = point-lewm:cube ]; then
  train="--steps-per-epoch 150 --max-steps 300 $train"
fi
data="$work/data/$scene" run="$work/runs/$scene-$model"
pcjepa collect "$scene" --episodes "$episodes" --seed 0 --out "$data"
for args in "${extra_collect[@]}"; do
  # shellcheck disable=SC2086
  pcjepa collect "$scene" $args
done
# --resume continues a killed run (and starts one that has no trainer state yet).
# shellcheck disable=SC2086
OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} pcjepa train --model "$model" --data "$data" --out "$run" \
    --preset cpu $train --resume
from=$first_stage_from
for i in "${!stages[@]}"; do
  # shellcheck disable=SC2086
  OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} pcjepa train --model "$model" --data "$data" --out "$run-stage$((i + 2))" \
      --preset cpu --init-from "$run/$from.json" ${stages[$i]} --resume
  run="$run-stage$((i + 2))" from=${stage_from[$i]:-best}
done
# The checkpoint that planned best in training, under the name the project ships it as.
ckpt="$work/checkpoints/$scene-$model-cpu"
python -c "import sys; from torchrl_pcjepa.models import copy_world_model; copy_world_model(*sys.argv[1:])" \
    "$run/best.json" "$ckpt"
OMP_NUM_THREADS=1 pcjepa eval --ckpt "$ckpt.json" --data "$data" --seeds 10 --episodes "$episodes_per_seed" --workers 2 \
    --out "$work/eval/$scene-$model-10x$episodes_per_seed"
pcjepa eval --policy random --data "$data" --seeds 10 --episodes "$episodes_per_seed" --workers 2 \
    --out "$work/eval/$scene-random-10x$episodes_per_seed"
pcjepa compare "$work/eval/$scene-$model-10x$episodes_per_seed" "$work/eval/$scene-random-10x$episodes_per_seed"
