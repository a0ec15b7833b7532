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
#
# `envs` keeps the state recipe's updates per env step and steps more envs each time
# (ENVS="128x64 256x64 512x64 256x32": envs x updates per env step, one seed each, ENVS_LIMIT s
# a run, default 110): the learner's step, not the envs, sets an env step's time (13.5 ms at
# 64 x 64, 64 updates of 0.21 ms), so more envs bring more episodes a second, at fewer updates
# per transition. Whether the episodes to 95% grow slower than the envs is what it measures.
source bench/gpu_setup.sh
# Kept across device calls on a warm machine: runs/ is ignored by git, so it stays there.
export MJX_REACH_COMPILE_CACHE=$PWD/runs/compile_cache
which=${1:-all}
[ "$which" = curl ] || rm -rf "$MJX_REACH_COMPILE_CACHE"

# --eval-episodes 1024: the run keeps the greedy program of the evaluation below
# (`launch.greedy_program`, keyed by its episodes), so `train.py eval` reads it back; at the
# default 256 the 1,024-episode evaluation traced and compiled its own (49 s, then 19 s warm, on
# the H200 of 2026-12-25).
STATE=(--num-envs 64 --episodes 3000 --updates-per-step 64 --checkpoint-every 0
  --eval-episodes 1024)
# CURL_FLAGS adds to the card's command, e.g. CURL_FLAGS="--curl.update separate
# --curl.compute-dtype float32" for CURL's two steps in float32, the default until 2026-12-24
# (docs/PERFORMANCE.md).
read -r -a curl_flags <<< "${CURL_FLAGS:-}"
CURL=(--pipeline curl --num-envs 64 --checkpoint-every 0 "${curl_flags[@]}")
sweep() {  # archive name, time limit (s) a run, then one "run name|train.py flags" per run
  # Each run alone on the GPU. More curves than a device call brings back, so they travel as one
  # archive, rewritten after each run (a call cut short keeps the runs that finished).
  local archive=$1 limit=$2 spec name flags
  shift 2
  mkdir -p "/tmp/r/$archive"
  for spec in "$@"; do
    name=${spec%%|*}
    read -r -a flags <<< "${spec#*|}"
    timed "$name" "$limit" "${flags[@]}" --checkpoint-every 0 --eval-episodes 0 \
      --logdir "/tmp/r/$name"
    mv "$OUT/$name.csv" "/tmp/r/$archive/" 2>/dev/null
    cp "$OUT/times.txt" "/tmp/r/$archive/"
    tar czf "$OUT/$archive.tgz" -C "/tmp/r/$archive" .
  done
  python3 bench/time_to_success.py "/tmp/r/$archive" | tee -a "$OUT/logs.txt"
}
if [ "$which" = batch ]; then
  specs=()
  for spec in 512x64 1024x32 2048x16 4096x8; do
    batch=${spec%x*} updates=${spec#*x}
    for seed in 0 1; do
      flags="--num-envs 64 --episodes 3000 --batch-size $batch --updates-per-step $updates"
      specs+=("state_b${batch}_u${updates}_s$seed|$flags --seed $seed")
    done
  done
  sweep state_batch 120 "${specs[@]}"
  exit
fi
if [ "$which" = envs ]; then
  specs=()
  for spec in ${ENVS:-128x64 256x64 512x64 256x32}; do
    envs=${spec%x*} updates=${spec#*x}
    specs+=("state_e${envs}_u${updates}|--num-envs $envs --episodes 8000 --updates-per-step $updates")
  done
  sweep state_envs "${ENVS_LIMIT:-110}" "${specs[@]}"
  exit
fi
if [ "$which" != curl ]; then
  timed state_cold 150 "${STATE[@]}" --logdir /tmp/r/state_cold
  timed state_warm 150 "${STATE[@]}" --logdir /tmp/r/state_warm
  # The first evaluation after the runs (its program kept by them), then a second.
  timed eval_cold 90 eval --checkpoint /tmp/r/state_cold --episodes 1024
  timed eval_warm 90 eval --checkpoint /tmp/r/state_cold --episodes 1024
fi
if [ "$which" != state ]; then
  timed curl_cold 270 "${CURL[@]}" --logdir /tmp/r/curl_cold
  timed curl_warm 270 "${CURL[@]}" --logdir /tmp/r/curl_warm
fi
python3 bench/time_to_success.py "$OUT" | tee -a "$OUT/logs.txt"
