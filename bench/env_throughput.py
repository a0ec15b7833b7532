"""Rendered env steps/s: MJX physics + both 64x64 cameras, per renderer backend and env count.

Prints, in one run, for each env count: MJX physics alone, MJX physics + the pure-JAX ray caster,
MJX physics + the same caster as a fused Pallas kernel (`render_backend="pallas"`), MJX physics +
MJX's Warp renderer (where warp-lang is installed), and the baseline a user would otherwise pick:
the same scene stepped by MuJoCo on the CPU and drawn by `mujoco.Renderer` (one thread, EGL or
OSMesa), with each figure's ratio to that baseline. The baseline line names the GL renderer that
drew it; where that is a software rasteriser (Mesa's llvmpipe, as on a machine without a GPU) or
GL cannot start at all, the ratios are left out: they would measure the rasteriser, not MuJoCo.
Each column is compiled first, then the timed scans go round robin over the columns (the best of
`--repeats` kept for each), so a load that drifts during the run reaches every column alike.

`--randomize PRESET` adds, beside each caster (JAX, Pallas), the same env with the frames
randomised by that preset (`mjx_reach.randomize.PRESETS`) and prints, per env count, each
randomised rate over its clean one. Warp is left out of it (it cannot vary the colours, light
or fields of view).

    python bench/env_throughput.py --num-envs 16 64            # CPU
    python bench/env_throughput.py --num-envs 256 1024 4096 8192  # GPU
    python bench/env_throughput.py --num-envs 1024 8192 --randomize default  # GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import time
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from mjx_reach import randomize  # noqa: E402
from mjx_reach.env import CAMERAS, EnvConfig, ReachEnv  # noqa: E402
from mjx_reach.vec_env import VecReachEnv  # noqa: E402

RANDOMIZED = " + randomize"  # suffix of a randomised column's name


def compile_mjx(config: EnvConfig, num_envs: int, steps: int) -> tuple[Callable[[], float], float]:
    """(one timed scan -> its seconds, compile s) of `steps` batched env steps as one jitted
    `lax.scan`; each call continues from the last one's state."""
    venv = VecReachEnv(ReachEnv(config), num_envs)

    def rollout(state, key):
        def body(state, key):
            action = jax.random.uniform(key, (num_envs, 6), minval=-1.0, maxval=1.0)
            state = venv.step(state, action)
            # Touch the frames so the renderer cannot be dropped as dead code.
            checksum = jnp.sum(state.obs["pixels"][:, :, 0, 0, 0]) if config.render else 0
            return state, checksum

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    rollout = jax.jit(rollout)
    state = jax.jit(venv.reset)(jax.random.key(0))
    start = time.perf_counter()
    state, _ = jax.block_until_ready(rollout(state, jax.random.key(1)))
    compile_s = time.perf_counter() - start
    calls = iter(range(2, 2**31))

    def timed() -> float:
        nonlocal state
        start = time.perf_counter()
        state, _ = jax.block_until_ready(rollout(state, jax.random.key(next(calls))))
        return time.perf_counter() - start

    return timed, compile_s


SOFTWARE_GL = ("llvmpipe", "softpipe", "swrast")  # Mesa's CPU rasterisers


def time_mujoco_cpu(config: EnvConfig, num_envs: int, steps: int) -> tuple[float, str]:
    """(env steps/s, GL renderer name) of MuJoCo on the CPU + `mujoco.Renderer` for both
    cameras, one thread."""
    env = ReachEnv(config)
    model = env.mj_model
    datas = [mujoco.MjData(model) for _ in range(num_envs)]
    rng = np.random.default_rng(0)
    for data in datas:
        data.qpos[:] = np.asarray(config.home_qpos)
        mujoco.mj_forward(model, data)
    renderer = mujoco.Renderer(model, config.image_size, config.image_size)
    try:
        renderer.update_scene(datas[0], camera=CAMERAS[0])
        renderer.render()  # makes its context current, so GL can name itself
        from OpenGL import GL

        gl_name = GL.glGetString(GL.GL_RENDERER).decode()
        start = time.perf_counter()
        for _ in range(steps):
            for data in datas:
                data.ctrl[:] = rng.uniform(-1.0, 1.0, 6) * np.pi
                for _ in range(config.n_substeps):
                    mujoco.mj_step(model, data)
                for camera in CAMERAS:
                    renderer.update_scene(data, camera=camera)
                    renderer.render()
        elapsed = time.perf_counter() - start
    finally:
        renderer.close()
    return num_envs * steps / elapsed, gl_name


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--steps", type=int, default=20, help="env steps per timed scan")
    parser.add_argument("--repeats", type=int, default=3, help="timed scans; the best is kept")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--baseline-envs", type=int, default=16)
    parser.add_argument("--baseline-steps", type=int, default=10)
    parser.add_argument(
        "--randomize",
        choices=[p for p in randomize.PRESETS if p != "off"],
        help="also time each caster with the frames randomised by this preset, and the ratio",
    )
    args = parser.parse_args()

    device = jax.devices()[0]
    print(f"jax {jax.__version__} on {device.platform}: {device.device_kind}")
    print(f"mujoco {mujoco.__version__}, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    base = EnvConfig(image_size=args.image_size)
    what = f"MuJoCo CPU + mujoco.Renderer (1 thread, 2 cameras {args.image_size}x{args.image_size})"
    try:
        baseline, gl_name = time_mujoco_cpu(base, args.baseline_envs, args.baseline_steps)
    except Exception as e:  # no GL library, no display, no driver: the MJX figures still stand
        print(
            f"baseline: skipped, {what} cannot start with MUJOCO_GL={os.environ['MUJOCO_GL']} "
            f"({type(e).__name__}: {str(e).split('. ')[0][:120]}); install EGL (Debian libegl1) "
            "or OSMesa (libosmesa6, MUJOCO_GL=osmesa) for it"
        )
        baseline = None
    else:
        print(f"baseline: {what}, drawn by {gl_name}: {baseline:,.0f} env steps/s")
        if any(name in gl_name.lower() for name in SOFTWARE_GL):
            print("ratios left out: the baseline was drawn by a software rasteriser")
            baseline = None
    backends = {"physics only": EnvConfig(image_size=args.image_size)}
    backends["jax caster"] = EnvConfig(image_size=args.image_size, render=True)
    if jax.default_backend() == "gpu":  # the fused Pallas kernel is a Triton kernel
        backends["pallas caster"] = EnvConfig(
            image_size=args.image_size, render=True, render_backend="pallas"
        )
    else:
        print("pallas caster: skipped (a GPU kernel; off the GPU it runs in Pallas's interpreter)")
    if importlib.util.find_spec("warp") is not None:
        backends["warp renderer"] = EnvConfig(
            image_size=args.image_size, render=True, render_backend="warp"
        )
    else:
        print("warp renderer: skipped (warp-lang is not installed)")
    if args.randomize:
        ranges = randomize.PRESETS[args.randomize]
        print(f"randomize {args.randomize}: {ranges}")
        for name in [n for n in backends if "caster" in n]:
            config = dataclasses.replace(backends[name], randomize=ranges)
            backends = {**backends, name + RANDOMIZED: config}

    header = f"{'envs':>6} | " + " | ".join(f"{name:>28}" for name in backends)
    print(header)
    print("-" * len(header))
    for num_envs in args.num_envs:
        runs = {name: compile_mjx(c, num_envs, args.steps) for name, c in backends.items()}
        # Round robin over the columns, the best scan of each kept: a load that drifts during
        # the run (a shared machine) reaches every column alike, and so their ratios.
        best = dict.fromkeys(runs, float("inf"))
        for _ in range(args.repeats):
            for name, (timed, _) in runs.items():
                best[name] = min(best[name], timed())
        cells, rates = [], {}
        for name, (_, compile_s) in runs.items():
            rate = rates[name] = num_envs * args.steps / best[name]
            ratio = f"{rate / baseline:>7.1f}x" if baseline else ""
            cells.append(f"{rate:>11,.0f}/s {ratio} c{compile_s:>4.0f}s")
        print(f"{num_envs:>6} | " + " | ".join(f"{c:>28}" for c in cells), flush=True)
        costs = [
            f"{name}: {rates[name + RANDOMIZED] / rates[name]:.3f}x"
            for name in rates
            if name + RANDOMIZED in rates
        ]
        if costs:
            print(f"{'':>6}   randomised over clean env steps/s: " + ", ".join(costs), flush=True)
    ratio = ", ratio to the MuJoCo CPU baseline" if baseline else ""
    print(f"cells: env steps/s{ratio}, compile seconds")


if __name__ == "__main__":
    main()
