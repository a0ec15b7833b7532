#!/usr/bin/env bash
# The peer baseline of issue 17 on one GPU, one device call per task (each under 10 minutes):
#   bash bench/gpu_brax_baseline.sh state    # Brax PPO, then our SAC (train.py), then Brax SAC
#   bash bench/gpu_brax_baseline.sh pixels   # our curl (train.py), then Brax vision PPO
# Runs one after another, never sharing the GPU, so the wall clocks compare. Needs the project's
# wheels in .whl/ (bench/gpu_setup.sh) plus brax's pure-Python ones: brax, jaxopt, ml-collections.
# Each run leaves its JSON lines (bench/brax_baseline.py) or its CSV and log tail in $OUT.
source bench/gpu_setup.sh

brax_run() {  # name, time limit (s), brax_baseline.py flags
  local name=$1 limit=$2
  shift 2
  # JSON lines reach $OUT as they come, so a call cut short keeps what was measured.
  timeout "$limit" python3 bench/brax_baseline.py "$@" 2>&1 | tee "/tmp/r/$name.log" \
    | grep --line-buffered '^{' > "$OUT/$name.jsonl"
  keep_log "$name" 12
}

ours_run() {  # name, time limit (s), train.py flags: train_run, then its figures as JSON
  train_run "$@"
  python3 bench/brax_baseline.py --ours "/tmp/r/$1/metrics.csv" >> "$OUT/$1.jsonl"
}

case "${1:-state}" in
  state)
    brax_run brax_ppo 260 --algo ppo
    ours_run ours_state 170 --num-envs 64 --episodes 3000 --updates-per-step 64
    brax_run brax_sac 300 --algo sac --num-timesteps 1000000
    ;;
  pixels)
    ours_run ours_curl 270 --pipeline curl --num-envs 64  # the card's command
    brax_run brax_vision_ppo 290 --algo vision-ppo
    ;;
  *)
    echo "usage: bash bench/gpu_brax_baseline.sh state|pixels" >&2
    exit 2
    ;;
esac
