#!/usr/bin/env bash
# The seed axis on one GPU: wall clock of --seeds 3 against --seeds 1 for the state run and the
# card's curl command cut to 1,000 episodes so both fit one device call (one run at a time, each
# with an empty compile cache), and the GPU memory
# each peaks at (XLA's preallocation off, nvidia-smi sampled every second). Prints the
# time_to_success table and the peaks; keeps each CSV and log in $OUT.
#
# From the repo root on the GPU machine, with .whl carried (README "Versions"):
#   bash bench/gpu_seeds.sh [state|curl|all] [seed counts, default "1 3"]
source bench/gpu_setup.sh
export MJX_REACH_COMPILE_CACHE=off XLA_PYTHON_CLIENT_PREALLOCATE=false
which=${1:-all}
counts=${2:-1 3}

peak() {  # name, then the command: its peak GPU memory (MiB) into $OUT/memory.txt
  local name=$1 max=0 used pid
  shift
  "$@" &
  pid=$!
  while kill -0 "$pid" 2>/dev/null; do
    used=$(nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits | head -1)
    [ "$used" -gt "$max" ] && max=$used
    sleep 1
  done
  wait "$pid"
  echo "$name ${max} MiB" | tee -a "$OUT/memory.txt"
}

STATE=(--num-envs 64 --episodes 3000 --updates-per-step 64 --checkpoint-every 0)
CURL=(--pipeline curl --num-envs 64 --episodes 1000 --checkpoint-every 0)
for n in $counts; do
  [ "$which" != curl ] && peak "state_s$n" timed "state_s$n" 240 "${STATE[@]}" --seeds "$n" \
    --logdir "/tmp/r/state_s$n"
  [ "$which" != state ] && peak "curl_s$n" timed "curl_s$n" 420 "${CURL[@]}" --seeds "$n" \
    --logdir "/tmp/r/curl_s$n"
done
python3 bench/time_to_success.py "$OUT" | tee -a "$OUT/logs.txt"
cat "$OUT/memory.txt" >> "$OUT/logs.txt"
