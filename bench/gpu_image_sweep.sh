#!/usr/bin/env bash
# Issue 14's `image+demos` cell (32.0% at 3,000 episodes against the paper's 81.3%; it peaked at
# 42.1% near 1,300 episodes and fell) under four recipes side by side, one device call (under
# 10 minutes). The paper's pipeline as it is (raw frames, no augmentation, 256 demos in their own
# buffer); one seed each, four runs at once, so the wall clocks are shared-GPU figures. The cell
# ran at the GPU preset's 16 updates per env step without cloning. Without augmentation a
# raw-image critic overfits its replay (DrQ's finding), and a high update ratio gives it more
# passes to do so; cloning the demos lifted every pipeline that clones (docs/RESULTS.md). Each
# curve into $OUT/image_<name>.csv.
#
# From the repo root on the GPU machine, with .whl carried:   bash bench/gpu_image_sweep.sh
source bench/gpu_setup.sh
EPISODES=${EPISODES:-2000}
IMAGE=(--pipeline image --num-envs 64 --demos 256 --demo-mode separate --episodes "$EPISODES"
  --eval-episodes 0)
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.2
train_run image_g4 480 "${IMAGE[@]}" --updates-per-step 4 &
train_run image_g8 480 "${IMAGE[@]}" --updates-per-step 8 &
train_run image_g16_bc10 480 "${IMAGE[@]}" --bc-weight 10 &
train_run image_g8_bc10 480 "${IMAGE[@]}" --updates-per-step 8 --bc-weight 10 &
wait
