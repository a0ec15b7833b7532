"""Per-step latency of an exported NumPy policy (`mjx_reach.policy`): the time of one `act` call.

    python bench/policy_latency.py                        # state, curl and boxes, full size
    python bench/policy_latency.py --policy policy.npz    # a file of `train.py export`

Without --policy it exports the default networks of the `state`, `curl` (64x64 frames, the
paper's 2-conv encoder) and `boxes` (a width-1.0 detector) pipelines with fresh weights (the
time does not depend on their values) into a temporary folder. Each policy then acts on fixed
frames and joints for --warmup calls, then --steps timed calls, one episode of 100 steps after
another (`reset` between them, so the boxes policy detects on every 5th step as it would on the
arm). Prints the median, 90th percentile and worst step in ms, one JSON line per policy.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from mjx_reach import policy


def build(folder: Path) -> list[Path]:
    """The default state, curl and boxes actors (and detector), exported with fresh weights."""
    import jax

    from mjx_reach import export, sac
    from mjx_reach.detector.config import ModelConfig
    from mjx_reach.detector.model import Detector, init_params
    from mjx_reach.env import EnvConfig
    from mjx_reach.pipelines import get_pipeline

    key, size = jax.random.key(0), EnvConfig().image_size
    joints = np.zeros((1, 6), np.float32)
    examples = {
        "state": {"joints": joints, "tip": np.zeros((1, 3)), "target": np.zeros((1, 3))},
        "curl": {"joints": joints, "pixels": np.zeros((1, 2, size, size, 3), np.uint8)},
        "boxes": {"joints": joints, "boxes": np.zeros((1, 5), np.float32)},
    }
    det_config = ModelConfig(image_size=size)
    init_detector = jax.jit(init_params, static_argnums=0)
    trained = Detector(det_config, init_detector(det_config, key))
    init_agent = jax.jit(sac.init, static_argnums=(2, 3, 4))
    paths = []
    for name, obs in examples.items():
        pipe = get_pipeline(name)
        cfg = sac.SACConfig(share_encoder=pipe.share_encoder)
        agent = init_agent(key, obs, 6, cfg, pipe.make_encoder())
        meta, arrays = export.policy_arrays(agent, pipe, EnvConfig(), trained)
        paths.append(export.write(folder / f"{name}.npz", meta, arrays))
    return paths


def measure(path: Path, warmup: int, steps: int) -> dict:
    pi = policy.load(path)
    rng = np.random.default_rng(0)
    shape = pi.meta["observation"].get("pixels", {"shape": [2, 64, 64, 3]})["shape"]
    frames = rng.integers(0, 256, shape, dtype=np.uint8)
    joints = np.asarray([0.0, -2.0, 1.3, -0.87, -1.5708, 0.0], np.float32)
    extra = {}
    if pi.pipeline == "state":
        frames, extra = None, {"tip": np.zeros(3), "target": np.full(3, 0.2)}
    episode = pi.meta["action"]["episode_length"]
    det = pi.meta.get("detector")
    every = det["every"] if det and det["mode"] == "boxes" else episode  # pixel: step 0 only
    times, detects = [], []
    for i in range(warmup + steps):
        if i % episode == 0:
            pi.reset()
        detects.append(pi.step % every == 0)
        tick = time.perf_counter()
        pi.act(frames, joints, **extra)
        times.append(time.perf_counter() - tick)
    ms, detects = np.asarray(times[warmup:]) * 1e3, np.asarray(detects[warmup:])
    result = {
        "policy": str(path.name),
        "pipeline": pi.pipeline,
        "steps": steps,
        "median_ms": round(float(np.median(ms)), 3),
        "p90_ms": round(float(np.percentile(ms, 90)), 3),
        "max_ms": round(float(ms.max()), 3),
        "control_period_ms": pi.meta["action"]["control_dt"] * 1e3,
    }
    if det:  # the steps that run the detector, and the others
        result["detect_step_median_ms"] = round(float(np.median(ms[detects])), 3)
        result["other_step_median_ms"] = round(float(np.median(ms[~detects])), 3)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, nargs="*", help="exported .npz files to time")
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    print(f"CPU: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"NumPy {np.__version__}, OPENBLAS_NUM_THREADS={threads}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        paths = args.policy or build(Path(tmp))
        for path in paths:
            print(json.dumps(measure(path, args.warmup, args.steps)))


if __name__ == "__main__":
    main()
