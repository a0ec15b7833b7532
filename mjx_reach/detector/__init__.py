"""MobileNet-SSD-lite detector of the robot's head and the ball on the front camera.

SSD (Liu et al. 2016, "SSD: Single Shot MultiBox Detector"), as the paper's first and second
pipelines use it, one room per job:

- `config`: the nested settings (`ModelConfig`, `FitConfig`, `InferenceConfig`, `DataConfig`);
- `boxes`: default boxes, IoU, offset encoding, matching, NMS;
- `model`: the network (`SSDLite`), inference (`make_detect`) and the `Detector` record;
- `data`: simulated, exactly labelled front-camera frames;
- `fit`: SSD's multibox loss and the training step;
- `metrics`: AP@0.5 per class and the ball-centre error on held-out frames;
- `saved`: `save_detector` / `load_detector`;
- `__main__`: `python -m mjx_reach.detector train` and `eval`.

The env loop (`detector_obs.py`) imports `config`, `boxes` and `model` only. This file imports
nothing, so loading one room loads only what that room needs. Measured accuracy and speed are in
docs/RESULTS.md and docs/PERFORMANCE.md.
"""
