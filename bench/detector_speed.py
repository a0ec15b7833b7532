"""Throughput of the SSD-lite detector: frame generation, training and inference (frames/s).

    python bench/detector_speed.py --batch-size 256 --width-mult 1.0

Each phase is compiled first, then timed over `--iters` calls (block_until_ready after each).
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from mjx_reach.detector.config import DetectorConfig, ModelConfig
from mjx_reach.detector.data import make_dataset_batch
from mjx_reach.detector.fit import init_train_state, make_train_chunk
from mjx_reach.detector.model import init_params, make_detect


def _time(fn, iters: int) -> float:
    jax.block_until_ready(fn(0))  # compile
    t0 = time.perf_counter()
    for i in range(iters):
        jax.block_until_ready(fn(i + 1))
    return (time.perf_counter() - t0) / iters


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--width-mult", type=float, default=1.0)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--train-steps-per-call", type=int, default=10)
    args = parser.parse_args()
    cfg = DetectorConfig(model=ModelConfig(width_mult=args.width_mult))
    n, key = args.batch_size, jax.random.key(0)

    gen = jax.jit(make_dataset_batch, static_argnums=(1, 2))
    t_gen = _time(lambda i: gen(jax.random.fold_in(key, i), n, cfg), args.iters)

    batch = gen(key, n, cfg)
    params = init_params(cfg.model, key)
    detect = make_detect(cfg.model, cfg.inference)
    t_det = _time(lambda i: detect(params, batch.images), args.iters)

    k = args.train_steps_per_call
    chunk = make_train_chunk(cfg, n, k)
    holder = {"state": init_train_state(cfg, key)}

    def train(i):
        holder["state"], metrics = chunk(holder["state"], jax.random.fold_in(key, i))
        return metrics

    t_train = _time(train, max(1, args.iters // 2)) / k
    result = {
        "device": str(jax.devices()[0]),
        "batch_size": n,
        "width_mult": args.width_mult,
        "generate_frames_per_s": n / t_gen,
        "detect_frames_per_s": n / t_det,
        "train_steps_per_s": 1 / t_train,
        "train_frames_per_s (incl. generation)": n / t_train,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
