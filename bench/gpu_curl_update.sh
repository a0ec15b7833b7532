#!/usr/bin/env bash
# Issue 15's pixel learner on one GPU (carry .whl): the card's curl epoch (64 envs x 100 steps,
# 16 updates of batch 512 per env step) timed and profiled with CURL's two steps in float32,
# then with the joint step that encodes each view once (CurlConfig.update), in float32 and
# bfloat16 (curl's default since 2026-12-24); each epoch's line lands in $OUT/curl_epochs.txt as
# it is printed. `learn` instead trains the card's command with the joint step in float32, 3
# seeds, into $OUT/curl_joint.csv; `learn-bf16` the same with bf16 encoders (2.16x CURL's two
# steps' updates/s on an H100), into $OUT/curl_joint_bf16.csv.
#   bash bench/gpu_curl_update.sh              # about 4 min on an H100 (measured)
#   bash bench/gpu_curl_update.sh learn        # at most 8 min (its limit)
#   bash bench/gpu_curl_update.sh learn-bf16   # at most 8 min (its limit)
source bench/gpu_setup.sh
epoch() {  # time limit (s), more pixel_epoch.py flags
  local limit=$1
  shift
  timeout "$limit" python3 bench/pixel_epoch.py --pipeline curl --num-envs 64 --epochs D \
    --repeats 2 "$@" 2>&1 | tee -a "$OUT/curl_epochs.txt"
}
case "${1:-epochs}" in
  epochs)
    epoch 200 --profile /tmp/r/profile --curl-update separate --compute-dtype float32
    epoch 150 --curl-update joint --compute-dtype float32
    epoch 150 --curl-update joint --compute-dtype bfloat16
    ;;
  learn)
    train_run curl_joint 480 --pipeline curl --num-envs 64 --seeds 3 --curl.update joint \
      --curl.compute-dtype float32 --eval-episodes 0
    ;;
  learn-bf16)
    train_run curl_joint_bf16 480 --pipeline curl --num-envs 64 --seeds 3 --curl.update joint \
      --curl.compute-dtype bfloat16 --eval-episodes 0
    ;;
  *)
    echo "usage: bash bench/gpu_curl_update.sh [epochs|learn|learn-bf16]" >&2
    exit 2
    ;;
esac
