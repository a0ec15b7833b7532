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
`--epochs D` times D alone (about a quarter of the compiling). `--profile DIR` then traces one
more epoch D with `jax.profiler` (a Perfetto trace under DIR; no second compile) and prints where
its device time went: busy share of the wall clock, and the kernels that took most of it.

    python bench/pixel_epoch.py --pipeline curl --num-envs 64      # GPU
    python bench/pixel_epoch.py --pipeline curl --num-envs 64 --epochs D --profile /tmp/prof
    python bench/pixel_epoch.py --pipeline curl --num-envs 64 --epochs D --curl-update separate \
        --compute-dtype float32          # CURL's two steps in float32, the default until 2026-12-24
    python bench/pixel_epoch.py --pipeline state --num-envs 64 --updates-per-step 64 --steps 50 \
        --epochs D --profile /tmp/prof     # the state recipe's epoch: its kernels per update
    python bench/pixel_epoch.py --pipeline image --num-envs 4 --batch-size 16 \
        --updates-per-step 2 --steps 10 --image-size 16           # a CPU check of the script
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import gzip
import json
import pathlib
import time

import jax

from mjx_reach import curl, sac, training
from mjx_reach.env import EnvConfig


def time_epoch(
    trainer: training.Trainer, repeats: int, trace_dir: str | None = None
) -> tuple[float, pathlib.Path | None, float]:
    """Best wall seconds of one jitted epoch (after a compile + warm-up epoch).

    With `trace_dir`, one more epoch is traced with `jax.profiler` (Perfetto); -> (best seconds,
    the trace file or None, the traced epoch's seconds).
    """
    state = jax.jit(trainer.init)(jax.random.key(0))
    epoch = jax.jit(trainer.make_epoch(), donate_argnums=0)
    state, _ = jax.block_until_ready(epoch(state))
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        state, _ = jax.block_until_ready(epoch(state))
        best = min(best, time.perf_counter() - start)
    if trace_dir is None:
        return best, None, float("nan")
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        start = time.perf_counter()
        jax.block_until_ready(epoch(state))
        traced = time.perf_counter() - start
    traces = pathlib.Path(trace_dir).rglob("perfetto_trace.json.gz")
    return best, max(traces, key=lambda p: p.stat().st_mtime), traced


def kernel_kind(name: str) -> str:
    """A coarse kind of a device kernel, from its name (cuDNN/cuBLAS/XLA naming)."""
    lowered = name.lower()
    for kind, marks in (
        ("convolution", ("conv", "cudnn", "implicit_gemm", "wgrad", "dgrad", "xmma_fprop")),
        ("matmul", ("gemm", "cutlass", "cublas", "sm90_xmma", "triton_gemm", "dot")),
        ("copy / memset", ("memcpy", "memset", "copy")),
        ("reduction", ("reduce", "reduction")),
        ("sort / gather / scatter", ("sort", "gather", "scatter", "dynamic_slice", "dynamic-")),
        ("fusion (elementwise)", ("fusion", "loop_", "input_", "triton")),
    ):
        if any(mark in lowered for mark in marks):
            return kind
    return "other"


def summarise_trace(
    path: pathlib.Path, wall: float, updates: int | None = None, top: int = 25
) -> list[str]:
    """Lines on the device events of a Perfetto trace: busy time, by kind, the top kernels;
    with `updates` (gradient steps in the traced epoch), the device events per step."""
    events = json.loads(gzip.decompress(path.read_bytes()))["traceEvents"]
    devices = {
        e["pid"]
        for e in events
        if e.get("ph") == "M"
        and e.get("name") == "process_name"
        and "/device:" in e["args"]["name"]
        and "CPU" not in e["args"]["name"]
    }
    kernels = [e for e in events if e.get("ph") == "X" and e.get("pid") in devices]
    if not kernels:
        return [f"  no device events in {path} (a CPU run, or no CUPTI): nothing to summarise"]
    intervals = sorted((e["ts"], e["ts"] + e["dur"]) for e in kernels)
    busy, end = 0.0, -float("inf")
    for start, stop in intervals:  # union of the kernels' intervals, in microseconds
        busy += max(0.0, stop - max(start, end))
        end = max(end, stop)
    total = sum(e["dur"] for e in kernels)
    by_kind: collections.Counter[str] = collections.Counter()
    by_name: collections.Counter[str] = collections.Counter()
    count: collections.Counter[str] = collections.Counter()
    for e in kernels:
        by_kind[kernel_kind(e["name"])] += e["dur"]
        by_name[e["name"]] += e["dur"]
        count[e["name"]] += 1
    lines = [
        f"  profile ({path}): {len(kernels):,} device events, mean {total / len(kernels):.1f} us; "
        f"busy {busy / 1e6:.3f} s of the traced epoch's {wall:.3f} s "
        f"({100 * busy / 1e6 / wall:.1f}%)",
    ]
    if updates:
        lines.append(
            f"  per gradient step: {len(kernels) / updates:.1f} device events, "
            f"{total / updates:.1f} us of them, {busy / updates:.1f} us busy, "
            f"{wall * 1e6 / updates:.1f} us of wall clock"
        )
    lines.append("  by kind (share of summed event time):")
    lines += [
        f"    {k:<26} {v / 1e6:8.3f} s {100 * v / total:5.1f}%" for k, v in by_kind.most_common()
    ]
    lines.append(f"  top {top} kernels: seconds, share, calls, mean us, name")
    for name, seconds in by_name.most_common(top):
        lines.append(
            f"    {seconds / 1e6:7.3f} s {100 * seconds / total:5.1f}% {count[name]:7,} "
            f"{seconds / count[name]:8.1f}  {name[:110]}"
        )
    return lines


def make_trainer(
    pipeline: str,
    num_envs: int,
    steps: int,
    config: sac.SACConfig,
    env_config: EnvConfig,
    compute_dtype: str = curl.CurlConfig().compute_dtype,
    curl_update: str = curl.CurlConfig().update,
) -> training.Trainer:
    """The `Trainer` of one epoch of `steps` env steps, as train.py builds it."""
    train_config = training.TrainConfig(pipeline=pipeline, num_envs=num_envs, steps_per_epoch=steps)
    curl_config = curl.CurlConfig(compute_dtype=compute_dtype, update=curl_update)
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
    parser.add_argument(
        "--pipeline",
        choices=("image", "curl", "state"),
        default="curl",
        help="state: epochs B and D are A and C (time it with --epochs D)",
    )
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
        default=curl.CurlConfig().compute_dtype,
        help="the curl encoders' compute dtype (CurlConfig.compute_dtype; curl pipeline only)",
    )
    parser.add_argument(
        "--curl-update",
        choices=("separate", "joint"),
        default=curl.CurlConfig().update,
        help="the curl step (CurlConfig.update): CURL's two steps, or one that encodes once",
    )
    parser.add_argument(
        "--epochs",
        nargs="+",
        choices=tuple("ABCD"),
        default=list("ABCD"),
        help="which epochs to time (D alone: the epoch's env steps/s and updates/s)",
    )
    parser.add_argument(
        "--profile",
        metavar="DIR",
        help="then trace one more epoch D into DIR and print where its device time went",
    )
    args = parser.parse_args()
    backend = args.render_backend or ("pallas" if jax.default_backend() == "gpu" else "jax")
    env_config = EnvConfig(image_size=args.image_size, render_backend=backend)
    sac_config = warm_sac_config(args.batch_size, args.updates_per_step, args.steps, args.num_envs)
    cold = dataclasses.replace(sac_config, min_replay_size=10**9)  # never updates

    def trainer(pipeline: str, config: sac.SACConfig) -> training.Trainer:
        return make_trainer(
            pipeline,
            args.num_envs,
            args.steps,
            config,
            env_config,
            args.compute_dtype,
            args.curl_update,
        )

    device = jax.devices()[0]
    print(
        f"{args.pipeline} epoch on {device.platform} ({device.device_kind}): {args.num_envs} "
        f"envs x {args.steps} steps, {args.updates_per_step} updates of batch {args.batch_size} "
        f"per step, {args.image_size}px frames, {backend} renderer, {args.compute_dtype} encoders, "
        f"{args.curl_update} curl update",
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
        trace_dir = args.profile if name == "D" else None
        t[name], trace, traced = time_epoch(trainer(*builds[name]), args.repeats, trace_dir)
        spent = time.perf_counter() - start
        line = f"  epoch {name}: {t[name]:.3f} s (compile and timing {spent:.0f} s)"
        if name == "D":
            steps = args.steps * args.num_envs
            updates = args.steps * args.updates_per_step
            line += f" = {steps / t['D']:,.1f} env steps/s, {updates / t['D']:,.1f} updates/s"
        print(line, flush=True)
        if trace is not None:
            updates = args.steps * args.updates_per_step
            print("\n".join(summarise_trace(trace, traced, updates)), flush=True)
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
