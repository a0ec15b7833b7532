#!/usr/bin/env bash
# The GPU measurements of docs/RESULTS.md still to make, in one device call (about 9 minutes).
#
# From the repo root on the GPU machine, with the project's wheels carried as .whl/ (built here by
# `../shared/device/wheels.sh tyro docstring-parser typeguard tqdm glfw pyopengl absl-py
# mujoco-studio tensorboardX`):   bash bench/gpu_learning_runs.sh
# The state run goes alone (its wall clock is a target). Then the detector's speed is measured
# alone, and its training (as many steps as fit in DET_TRAIN_S seconds at that speed, at most
# 20,000, then the pixel pipeline on it) shares the GPU with an image run and a sparse run, whose
# wall clocks are so upper bounds. Each step leaves its CSV, JSON or log lines in $OUT as it ends
# (at most 8 files: the device returns no more), so a call cut short keeps what finished.
source bench/gpu_setup.sh
DET_TRAIN_S=${DET_TRAIN_S:-120}

run() {  # name, time limit (s), train.py flags
  local name=$1 limit=$2
  shift 2
  timeout "$limit" python3 train.py "$@" --checkpoint-every 0 --logdir "/tmp/r/$name" \
    > "/tmp/r/$name.log" 2>&1
  cp "/tmp/r/$name/metrics.csv" "$OUT/$name.csv"
  keep_log "$name"
}

speed() {  # batch size, extra flags: one JSON line per measurement in det_speed.jsonl
  python3 bench/detector_speed.py --batch-size "$@" 2>> /tmp/r/speed.log \
    | sed -n '/^{/,/^}/p' | python3 -c "import json,sys; print(json.dumps(json.load(sys.stdin)))" \
    >> "$OUT/det_speed.jsonl"
}

run state_g64 170 --num-envs 64 --episodes 3000 --updates-per-step 64

speed 256
steps=$(tail -n 1 "$OUT/det_speed.jsonl" | python3 -c "import json,sys; r=json.load(sys.stdin); \
print(max(1000, min(20000, int(r['train_steps_per_s'] * $DET_TRAIN_S) // 100 * 100)))" || echo 8000)
echo "detector: $steps steps of batch 256" >> "$OUT/logs.txt"

export XLA_PYTHON_CLIENT_MEM_FRACTION=0.3
run image_demos 330 --pipeline image --num-envs 64 --demos 256 --demo-mode separate \
  --episodes 3000 &
run sparse_sep 300 --num-envs 64 --episodes 3000 --reward sparse --demos 256 \
  --demo-mode separate --demo-fraction 0.5 --updates-per-step 32 &
(
  timeout $((DET_TRAIN_S + 120)) python3 -m mjx_reach.detector train --steps "$steps" \
    --batch-size 256 --learning-rate 3e-3 --chunk 200 --eval-frames 4096 --out /tmp/r/det \
    > /tmp/r/det.log 2>&1
  keep_log det
  tar cf "$OUT/det.tar" -C /tmp/r det
  run pixel_demos 150 --pipeline pixel --detector /tmp/r/det --num-envs 64 --demos 256 \
    --demo-mode separate --episodes 3000 &
  run pixel_bc 150 --pipeline pixel --detector /tmp/r/det --num-envs 64 --demos 256 \
    --demo-mode separate --bc-weight 10 --episodes 3000
  wait
  speed 4096 --iters 4 --train-steps-per-call 2
) &
wait
