#!/usr/bin/env bash
# Issue 14's `pixel` cell without demos (68.5% at 3,000 episodes against the paper's 82.0% at 30k,
# still rising) under five recipes side by side, one device call (under 10 minutes). The ball's
# pixel comes from the true boxes (`--true-boxes`, the table's `pixel-truth` row), so no detector
# is trained and the runs measure the learner, not the detector. The observation fixes the ball's
# camera ray but not its depth, so the same observation has returns that differ with the unseen
# depth: the cell's critic loss rose from 1.8 to 18 over its run. The recipes: the default (64
# updates per env step), fewer updates (a noisy target fitted less often), 3-step returns (the
# sweep's reward reaches the start of the episode sooner) and a higher entropy target (the sweep
# along the ray has to be found by exploring). 3 seeds each (vmapped), five runs at once, so the
# wall clocks are shared-GPU figures. Each curve into $OUT/pixel_<name>.csv as it trains.
#
# From the repo root on the GPU machine, with .whl carried:   bash bench/gpu_pixel_nodemo_sweep.sh
source bench/gpu_setup.sh
EPISODES=${EPISODES:-3000}
LIMIT=${LIMIT:-500}
PIXEL=(--pipeline pixel --true-boxes --num-envs 64 --seeds 3 --episodes "$EPISODES"
  --eval-episodes 0)
export XLA_PYTHON_CLIENT_PREALLOCATE=false
train_run pixel_u64 "$LIMIT" "${PIXEL[@]}" &
train_run pixel_u32 "$LIMIT" "${PIXEL[@]}" --updates-per-step 32 &
train_run pixel_u16 "$LIMIT" "${PIXEL[@]}" --updates-per-step 16 &
train_run pixel_n3 "$LIMIT" "${PIXEL[@]}" --n-step 3 &
train_run pixel_ent3 "$LIMIT" "${PIXEL[@]}" --target-entropy -3 &
wait
