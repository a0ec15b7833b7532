"""Where the time of a pixel pipeline's jitted epoch goes: physics, rendering, encoders, SAC.

Four epochs of the same size are compiled and timed, each as `train.py` runs it (one
`lax.scan` of collect + update steps from a warm replay buffer):

    A  state pipeline, collect only      physics (+ a tiny actor)
    B  pixel pipeline, collect only      + rendering both cameras (+ the actor's encoder)
    C  state pipeline, collect + update  + SAC's MLP updates
    D  pixel pipeline, collect + update  + the encoders in every update (and CURL's step)

so physics = A, rendering = B - A, SAC = C - A, encoders = D - B - (C - A), and D is the
epoch's env steps/s and updates/s. Collect-only epochs keep `min_replay_size` out of reach.
D is timed first and every epoch is printed as it comes (a call cut short keeps them);
`--epochs D` times D alone (about a quarter of the compiling).

    python bench/pixel_epoch.py --pipeline curl --num-envs 64      # GPU
    python bench/pixel_epoch.py --pipeline curl --num-envs 64 --epochs D --compute-dtype bfloat16
    python bench/pixel_epoch.py --pipeline image --num-envs 4 --batch-size 16 \
        --updates-per-step 2 --steps 10 --image-size 16           # a CPU check of the script
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

from mjx_reach import curl, sac, training
from mjx_reach.env import EnvConfig


def time_epoch(trainer: training.Trainer, repeats: int) -> float:
    """Best wall seconds of one jitted epoch (after a compile + warm-up epoch)."""
    state = jax.jit(trainer.init)(jax.random.key(0))
    epoch = jax.jit(trainer.make_epoch(), donate_argnums=0)
    state, _ = jax.block_until_ready(epoch(state))
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        state, _ = jax.block_until_ready(epoch(state))
        best = min(best, time.perf_counter() - start)
    return best


def make_trainer(
    pipeline: str,
    num_envs: int,
    steps: int,
    config: sac.SACConfig,
    env_config: EnvConfig,
    compute_dtype: str = "float32",
) -> training.Trainer:
    """The `Trainer` of one epoch of `steps` env steps, as train.py builds it."""
    train_config = training.TrainConfig(pipeline=pipeline, num_envs=num_envs, steps_per_epoch=steps)
    curl_config = curl.CurlConfig(compute_dtype=compute_dtype)
    return training.Trainer(train_config, env_config, config, curl_config)


def warm_sac_config(
    batch_size: int, updates_per_step: int, steps: int, num_envs: int
) -> sac.SACConfig:
    """SAC settings whose updates start once the compile epoch has filled the replay."""
    return sac.SACConfig(
        batch_size=batch_size,
        updates_per_step=updates_per_step,
        buffer_size=max(100_000, 4 * steps * num_envs),
        min_replay_size=steps * num_envs,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pipeline", choices=("image", "curl"), default="curl")
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--updates-per-step", type=int, default=16)
    parser.add_argument("--steps", type=int, default=100, help="env steps per epoch")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--render-backend", choices=("jax", "pallas"), default=None)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--compute-dtype",
        choices=("float32", "bfloat16"),
        default="float32",
        help="the curl encoders' compute dtype (CurlConfig.compute_dtype; curl pipeline only)",
    )
    parser.add_argument(
        "--epochs",
        nargs="+",
        choices=tuple("ABCD"),
        default=list("ABCD"),
        help="which epochs to time (D alone: the epoch's env steps/s and updates/s)",
    )
    args = parser.parse_args()
    backend = args.render_backend or ("pallas" if jax.default_backend() == "gpu" else "jax")
    env_config = EnvConfig(image_size=args.image_size, render_backend=backend)
    sac_config = warm_sac_config(args.batch_size, args.updates_per_step, args.steps, args.num_envs)
    cold = dataclasses.replace(sac_config, min_replay_size=10**9)  # never updates

    def trainer(pipeline: str, config: sac.SACConfig) -> training.Trainer:
        return make_trainer(
            pipeline, args.num_envs, args.steps, config, env_config, args.compute_dtype
        )

    device = jax.devices()[0]
    print(
        f"{args.pipeline} epoch on {device.platform} ({device.device_kind}): {args.num_envs} "
        f"envs x {args.steps} steps, {args.updates_per_step} updates of batch {args.batch_size} "
        f"per step, {args.image_size}px frames, {backend} renderer, {args.compute_dtype} encoders",
        flush=True,
    )
    # D first and each printed as it comes: a run cut short keeps the epoch's own figures.
    builds = {
        "D": (args.pipeline, sac_config),
        "A": ("state", cold),
        "B": (args.pipeline, cold),
        "C": ("state", sac_config),
    }
    t = {}
    for name in sorted(set(args.epochs), key="DABC".index):
        start = time.perf_counter()
        t[name] = time_epoch(trainer(*builds[name]), args.repeats)
        spent = time.perf_counter() - start
        line = f"  epoch {name}: {t[name]:.3f} s (compile and timing {spent:.0f} s)"
        if name == "D":
            steps = args.steps * args.num_envs
            updates = args.steps * args.updates_per_step
            line += f" = {steps / t['D']:,.1f} env steps/s, {updates / t['D']:,.1f} updates/s"
        print(line, flush=True)
    if set(t) != set("ABCD"):
        return
    parts = {
        "physics": t["A"],
        "rendering": t["B"] - t["A"],
        "SAC (MLP updates)": t["C"] - t["A"],
        "encoders in the updates": t["D"] - t["B"] - (t["C"] - t["A"]),
    }
    for name, seconds in parts.items():
        print(f"  {name:<24} {seconds:8.3f} s  {100 * seconds / t['D']:5.1f}%")


if __name__ == "__main__":
    main()
