#!/usr/bin/env bash
# Issue 14's `pixel` cell without demos, with the paper's critic (68.5% at 3,000 episodes against
# the paper's 82.0% at 30k, still rising: the table's `pixel-paper-critic` row), under five recipes
# side by side, one device call (under 10 minutes). The ball's pixel comes from the true boxes
# (`--true-boxes`, the table's `pixel-truth-paper-critic` row), so no detector is trained and the
# runs measure the learner, not the detector. The observation fixes the ball's
# camera ray but not its depth, so the same observation has returns that differ with the unseen
# depth: the cell's critic loss rose from 1.8 to 18 over its run. The recipes: the default (64
# updates per env step), fewer updates (a noisy target fitted less often), 3-step returns (the
# sweep's reward reaches the start of the episode sooner) and a higher entropy target (the sweep
# along the ray has to be found by exploring). 3 seeds each (vmapped), five runs at once, so the
# wall clocks are shared-GPU figures. Each curve into $OUT/<pipeline>_<name>.csv as it trains.
# RECIPES picks some (default: the first five): u128 is twice the default's updates, asym the
# default with a critic of the true state (`--asymmetric-critic True`: the actor still reads the
# joints and the ball's pixel alone, the critic the joints, tip and ball positions, so its
# targets no longer differ with a depth it cannot see). The other recipes keep the paper's
# critic (`--asymmetric-critic False`), the base they were measured against, although asym is
# `pixel`'s default since 2026-12-25.
#
# PIPELINE=boxes sweeps the `boxes` cell the same way (its bare distance, from the true boxes),
# and CRITIC=True gives every recipe the critic of the true state (then `asym` is the base).
# Each recipe's flags go after the pipeline's defaults (boxes: 3-step returns since 2026-12-25,
# so there u64 and n3 are the same run and n1 is the one-step one); `+` joins recipes (n5+ent3).
#
# From the repo root on the GPU machine, with .whl carried:   bash bench/gpu_pixel_nodemo_sweep.sh
#   RECIPES="asym u128" LIMIT=230 bash bench/gpu_pixel_nodemo_sweep.sh
#   PIPELINE=boxes CRITIC=True RECIPES="u64 u128 n3 ent3" bash bench/gpu_pixel_nodemo_sweep.sh
#   PIPELINE=boxes CRITIC=True RECIPES="n5 ent3 n5+ent3" bash bench/gpu_pixel_nodemo_sweep.sh
source bench/gpu_setup.sh
EPISODES=${EPISODES:-3000}
LIMIT=${LIMIT:-500}
RECIPES=${RECIPES:-u64 u32 u16 n3 ent3}
PIPELINE=${PIPELINE:-pixel}
PIXEL=(--pipeline "$PIPELINE" --true-boxes --num-envs 64 --seeds 3 --episodes "$EPISODES"
  --eval-episodes 0)
declare -A FLAGS=(
  [u64]="" [u32]="--updates-per-step 32" [u16]="--updates-per-step 16" [n3]="--n-step 3"
  [ent3]="--target-entropy -3" [u128]="--updates-per-step 128" [asym]="" [n1]="--n-step 1"
  [n5]="--n-step 5" [n8]="--n-step 8"
)
export XLA_PYTHON_CLIENT_PREALLOCATE=false
for recipe in $RECIPES; do
  critic=${CRITIC:-False}
  [ "$recipe" = asym ] && critic=True
  flags=()  # a recipe joins others with +, e.g. n5+ent3
  for part in ${recipe//+/ }; do
    [ -n "${FLAGS[$part]+set}" ] || { echo "unknown recipe $part; known: ${!FLAGS[*]}" >&2; exit 1; }
    read -r -a words <<< "${FLAGS[$part]}"
    flags+=("${words[@]}")
  done
  train_run "${PIPELINE}_$recipe" "$LIMIT" "${PIXEL[@]}" --asymmetric-critic "$critic" \
    "${flags[@]}" &
done
wait
