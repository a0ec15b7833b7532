#!/usr/bin/env bash
# Where a short run's time goes, with an empty and then a warm compile cache, on one GPU: the
# state run and the card's curl command, each twice in a row (same configuration, so the second
# loads every program from the cache), and `train.py eval` of 1,024 episodes twice. One run at a
# time, so each wall clock is the GPU's alone. Prints a table; keeps each CSV and log in $OUT.
#
# From the repo root on the GPU machine, with .whl carried (README "Versions"; built by
# `../shared/device/wheels.sh tyro docstring-parser typeguard tqdm glfw pyopengl absl-py
# mujoco-studio tensorboardX filelock flatbuffers`):   bash bench/gpu_compile_cache.sh [state|curl|all]
#
# `batch` instead trades updates for batch size in the state run, drawing the same samples per
# env step (batch x updates = 32,768): 512 x 64 (the recipe), 1,024 x 32,
# 2,048 x 16 and 4,096 x 8, seeds 0 and 1 each (seed 1's run loads seed 0's programs from the
# cache, so it is the warm-cache figure). Where a small learner's step is bound by kernel
# launches, a larger batch costs little more per update, and fewer updates cut learning time.
source bench/gpu_setup.sh
# Kept across device calls on a warm machine: runs/ is ignored by git, so it stays there.
export MJX_REACH_COMPILE_CACHE=$PWD/runs/compile_cache
which=${1:-all}
[ "$which" = curl ] || rm -rf "$MJX_REACH_COMPILE_CACHE"

STATE=(--num-envs 64 --episodes 3000 --updates-per-step 64 --checkpoint-every 0)
# CURL_FLAGS adds to the card's command, e.g. CURL_FLAGS="--curl.update separate
# --curl.compute-dtype float32" for CURL's two steps in float32, the default until 2026-12-24
# (docs/PERFORMANCE.md).
read -r -a curl_flags <<< "${CURL_FLAGS:-}"
CURL=(--pipeline curl --num-envs 64 --checkpoint-every 0 "${curl_flags[@]}")
if [ "$which" = batch ]; then
  # Eight curves: more files than a device call brings back, so they travel as one archive,
  # rewritten after each run (a call cut short keeps the runs that finished).
  mkdir -p /tmp/r/batch
  for spec in "512 64" "1024 32" "2048 16" "4096 8"; do
    read -r batch updates <<< "$spec"
    for seed in 0 1; do
      name=state_b${batch}_u${updates}_s$seed
      timed "$name" 120 --num-envs 64 --episodes 3000 --batch-size "$batch" \
        --updates-per-step "$updates" --seed "$seed" --checkpoint-every 0 --eval-episodes 0 \
        --logdir "/tmp/r/$name"
      mv "$OUT/$name.csv" /tmp/r/batch/ 2>/dev/null
      cp "$OUT/times.txt" /tmp/r/batch/
      tar czf "$OUT/state_batch.tgz" -C /tmp/r/batch .
    done
  done
  python3 bench/time_to_success.py /tmp/r/batch | tee -a "$OUT/logs.txt"
  exit
fi
if [ "$which" != curl ]; then
  timed state_cold 150 "${STATE[@]}" --logdir /tmp/r/state_cold
  timed state_warm 150 "${STATE[@]}" --logdir /tmp/r/state_warm
  timed eval_cold 90 eval --checkpoint /tmp/r/state_cold --episodes 1024
  timed eval_warm 90 eval --checkpoint /tmp/r/state_cold --episodes 1024
fi
if [ "$which" != state ]; then
  timed curl_cold 270 "${CURL[@]}" --logdir /tmp/r/curl_cold
  timed curl_warm 270 "${CURL[@]}" --logdir /tmp/r/curl_warm
fi
python3 bench/time_to_success.py "$OUT" | tee -a "$OUT/logs.txt"
