#!/usr/bin/env bash
# Where a short run's time goes, with an empty and then a warm compile cache, on one GPU: the
# state run and the card's curl command, each twice in a row (same configuration, so the second
# loads every program from the cache), and `train.py eval` of 1,024 episodes twice. One run at a
# time, so each wall clock is the GPU's alone. Prints a table; keeps each CSV and log in $OUT.
#
# From the repo root on the GPU machine, with .whl carried (README "Versions"; built by
# `../shared/device/wheels.sh tyro docstring-parser typeguard tqdm glfw pyopengl absl-py
# mujoco-studio tensorboardX filelock`):   bash bench/gpu_compile_cache.sh [state|curl|all]
source bench/gpu_setup.sh
# Kept across device calls on a warm machine: runs/ is ignored by git, so it stays there.
export MJX_REACH_COMPILE_CACHE=$PWD/runs/compile_cache
which=${1:-all}
[ "$which" = curl ] || rm -rf "$MJX_REACH_COMPILE_CACHE"

STATE=(--num-envs 64 --episodes 3000 --updates-per-step 64 --checkpoint-every 0)
CURL=(--pipeline curl --num-envs 64 --checkpoint-every 0)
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
