#!/usr/bin/env bash
# The GPU measurements of docs/RESULTS.md still to make, in one device call (about 7 minutes).
#
# From the repo root on the GPU machine, with the project's wheels carried as .whl/ (built here by
# `../shared/device/wheels.sh tyro docstring-parser typeguard tqdm glfw pyopengl absl-py
# mujoco-studio tensorboardX`):   bash bench/gpu_learning_runs.sh
# The state run goes alone (its wall clock is a target), then the detector's speed alone at both
# widths; then an image run and a sparse run share the GPU (their wall clocks are so upper bounds)
# while the speed at batch 4,096 waits for them. The detector pipelines' runs are in
# gpu_pixel_sweep.sh and gpu_pixel_final.sh. Each step leaves its CSV, JSON or log lines in $OUT
# as it ends, so a call cut short keeps what finished.
source bench/gpu_setup.sh


speed() {  # batch size, extra flags: one JSON line per measurement in det_speed.jsonl
  python3 bench/detector_speed.py --batch-size "$@" 2>> /tmp/r/speed.log \
    | sed -n '/^{/,/^}/p' | python3 -c "import json,sys; print(json.dumps(json.load(sys.stdin)))" \
    >> "$OUT/det_speed.jsonl"
}

train_run state_g64 170 --num-envs 64 --episodes 3000 --updates-per-step 64
speed 256
speed 256 --width-mult 1.5

export XLA_PYTHON_CLIENT_MEM_FRACTION=0.3
train_run image_demos 330 --pipeline image --num-envs 64 --demos 256 --demo-mode separate \
  --episodes 3000 &
train_run sparse_sep 300 --num-envs 64 --episodes 3000 --reward sparse --demos 256 \
  --demo-mode separate --demo-fraction 0.5 --updates-per-step 32 &
wait
speed 4096 --iters 4 --train-steps-per-call 2
speed 4096 --width-mult 1.5 --iters 4 --train-steps-per-call 2
