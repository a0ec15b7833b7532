"""Env renders/s of each render backend alone (both cameras), without physics.

For each env count: the pure-JAX caster ("jax"), the fused Pallas kernel ("pallas", one row per
tile shape and warp count asked for, plus the kernel alone without the decode into rgb) and MJX's
Warp renderer where warp-lang is installed. Poses are precomputed (random joint angles and ball
positions); each timed call is one jitted `lax.scan` of `--steps` renders that cycles through
`--pose-sets` batches of poses and keeps the frames in its carry, as an env step does. First it
checks the Pallas frames against the JAX caster's on the device (seg agreement, the depth check
of tests/test_render_pallas.py, and the smallest ray error that explains every depth difference);
`--randomize PRESET` checks them again under that preset's per-env draws (`render.Look` colours,
light and fields of view, moved cameras), so the kernel runs with a `Look` as Triton on a GPU.

    python bench/render_only.py --num-envs 1024 8192                       # GPU
    python bench/render_only.py --num-envs 8192 --tiles 8x16 16x16 16x32 --warps 1 2 4
    python bench/render_only.py --num-envs 256 --randomize distractor --steps 2 --repeats 1
    python bench/render_only.py --num-envs 4 --image-size 16 --steps 2     # CPU smoke test
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from importlib.resources import files

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_reach import randomize, render, render_pallas, renderers
from mjx_reach.env import CAMERAS, load_model, make_pose_sampler

BALL_LOW, BALL_HIGH = (0.15, -0.25, 0.05), (0.4, 0.25, 0.35)
ANGLES = (0.0, 1e-6, 1e-5, 1e-4, 1e-3)  # ray slacks (rad) tried by the check, smallest first


def make_poses(m: mujoco.MjModel, num_envs: int, sets: int, seed: int = 0):
    """(template Data (B, ...), poses): poses are geom_xpos, geom_xmat, cam_xpos, cam_xmat,
    each (S, B, ...) for S = `sets` batches of random states."""
    sample = make_pose_sampler(m, BALL_LOW, BALL_HIGH)
    datas = [sample(jax.random.key(seed + i), num_envs) for i in range(sets)]
    poses = tuple(
        jnp.stack([getattr(d, f) for d in datas])
        for f in ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat")
    )
    return datas[0], poses


def time_renderer(fn, out_of, template, poses, steps: int, repeats: int):
    """(renders/s median, best, compile s) of `steps` renders per jitted scan."""
    sets = poses[0].shape[0]
    num_envs = poses[0].shape[1]

    def loop(template, poses, carry):
        def body(carry, i):
            j = i % sets
            d = template.replace(
                geom_xpos=poses[0][j],
                geom_xmat=poses[1][j],
                cam_xpos=poses[2][j],
                cam_xmat=poses[3][j],
            )
            return out_of(fn(d)), None

        carry, _ = jax.lax.scan(body, carry, jnp.arange(steps))
        return carry

    loop = jax.jit(loop)
    carry0 = jax.eval_shape(lambda d: out_of(fn(d)), template)
    carry = jnp.zeros(carry0.shape, carry0.dtype)
    start = time.perf_counter()
    carry = jax.block_until_ready(loop(template, poses, carry))
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        carry = jax.block_until_ready(loop(template, poses, carry))
        times.append(time.perf_counter() - start)
    rate = num_envs * steps / statistics.median(times)
    return rate, num_envs * steps / min(times), compile_s


def compare(name: str, got, ref, slacks: dict[float, np.ndarray]) -> str:
    """One check line: `got`'s frames against `ref`'s (seg, the depth check of the tests, the
    smallest ray slack of `slacks` that covers every same-geom pixel, rgb)."""
    same = got.seg == ref.seg
    rel = np.abs(got.depth - ref.depth)[same] / ref.depth[same]
    covers = [a for a in ANGLES if np.all(render_pallas.depth_agrees(got, ref, slacks[a])[same])]
    ok = np.mean(same) >= 0.999 and render_pallas.RAY_SLACK in covers
    return (
        f"check {name}: seg agrees on {np.mean(same):.5%} of pixels; depth rel err <= "
        f"{render_pallas.DEPTH_RTOL:g} on {np.mean(rel <= render_pallas.DEPTH_RTOL):.4%} of "
        f"same-geom pixels (max {rel.max(initial=0):.2e}), every one a ray within "
        f"{f'{covers[0]:g} rad' if covers else f'more than {ANGLES[-1]:g} rad'}; rgb equal "
        f"on {np.mean(np.all(got.rgb == ref.rgb, axis=-1)):.4%}, "
        f"{len(np.unique(ref.seg)) - 1} geoms in view: {'OK' if ok else 'MISMATCH'}"
    )


def check_pallas(m, size, template, pallas, look=None, host_check=None) -> list[str]:
    """Pallas frames against the JAX caster's on this device, one line per renderer (`compare`);
    `look`: the envs' `render.Look` (None: the scene's own). Off the CPU, both renderers are also
    checked against the JAX caster on the host's CPU (float32 throughout: no TF32 products), and
    the device's caster again under `jax.default_matmul_precision("highest")`, so a mismatch
    says which renderer is off (`host_check`: do that or not; None: off the CPU only)."""
    batch = renderers.make_batch_renderer(m, size, size, len(template.qpos), cameras=CAMERAS)
    caster = jax.jit(lambda data: batch(data, look))
    ref = jax.device_get(caster(template))
    slacks = {a: np.asarray(render_pallas.depth_slack(caster, template, a)) for a in ANGLES}
    got = {name: jax.device_get(jax.jit(pr)(template, look)) for name, pr in pallas.items()}
    lines = [compare(name, frames, ref, slacks) for name, frames in got.items()]
    if host_check is None:
        host_check = jax.default_backend() != "cpu"
    if not host_check:
        return lines
    cpu = jax.devices("cpu")[0]
    with jax.default_device(cpu):
        on_cpu = jax.device_put((template, look), cpu)
        host = renderers.make_batch_renderer(m, size, size, len(template.qpos), cameras=CAMERAS)
        host_caster = jax.jit(lambda data: host(data, on_cpu[1]))
        host_ref = jax.device_get(host_caster(on_cpu[0]))
        host_slacks = {
            a: np.asarray(render_pallas.depth_slack(host_caster, on_cpu[0], a)) for a in ANGLES
        }
    with jax.default_matmul_precision("highest"):
        highest = jax.device_get(jax.jit(lambda data: batch(data, look))(template))
    platform = jax.default_backend()
    for name, frames in {
        f"jax caster on {platform}": ref,
        f"jax caster on {platform}, matmul precision highest": highest,
        **got,
    }.items():
        lines.append(
            compare(f"{name} against the jax caster on the cpu", frames, host_ref, host_slacks)
        )
    return lines


def check_randomized(preset: str, size: int, num_envs: int, pallas_args) -> list[str]:
    """`check_pallas` of fresh Pallas renderers (`pallas_args`: name -> (tile, warps)) under the
    per-env draws of randomisation `preset`, on its model (with the distractor where it has one)
    with its cameras moved."""
    ranges = randomize.PRESETS[preset]
    m = load_model(distractor=ranges.distractor)
    template, _ = make_poses(m, num_envs, 1)
    scene = render.make_scene(m, size, size, CAMERAS)
    randomizer = randomize.Randomizer(ranges, m, scene, (BALL_LOW, BALL_HIGH))
    draws = jax.jit(jax.vmap(randomizer.draw))(jax.random.split(jax.random.key(0), num_envs))
    moved = jax.jit(jax.vmap(randomizer.view))(template, draws)
    pallas = {
        f"{name} + randomize {preset}": render_pallas.PallasRenderer(
            m, size, size, CAMERAS, tile=tile, num_warps=warps
        )
        for name, (tile, warps) in pallas_args.items()
    }
    # The draws must change the frames, or agreeing under them would show nothing.
    caster = jax.jit(renderers.make_batch_renderer(m, size, size, 1, cameras=CAMERAS))
    clean, drawn = (
        jax.device_get(caster(d, k).rgb) for d, k in ((template, None), (moved, draws.look))
    )
    changed = np.mean(np.any(clean != drawn, axis=-1))
    return [
        f"randomize {preset}: the JAX caster's rgb changed by the draws on {changed:.2%} of pixels",
        *check_pallas(m, size, moved, pallas, draws.look),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1024, 8192])
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--backends", nargs="+", default=["jax", "pallas", "warp"])
    parser.add_argument(
        "--tiles",
        nargs="+",
        default=[f"{a}x{b}" for a, b in [render_pallas.DEFAULT_TILE]],
        help="pallas tile shapes, rows x cols (powers of two)",
    )
    parser.add_argument("--warps", type=int, nargs="+", default=[render_pallas.DEFAULT_NUM_WARPS])
    parser.add_argument("--steps", type=int, default=20, help="renders per timed scan")
    parser.add_argument("--repeats", type=int, default=5, help="timed scans (median reported)")
    parser.add_argument("--pose-sets", type=int, default=4, help="pose batches cycled through")
    parser.add_argument("--no-kernel-only", action="store_true", help="skip the keys-only rows")
    parser.add_argument(
        "--randomize",
        choices=[p for p in randomize.PRESETS if p != "off"],
        help="also check the Pallas frames under this preset's draws (a Look, moved cameras)",
    )
    args = parser.parse_args()

    device = jax.devices()[0]
    print(f"jax {jax.__version__} on {device.platform}: {device.device_kind}")
    m = mujoco.MjModel.from_xml_path(str(files("mjx_reach") / "assets" / "ur3_reach.xml"))
    size = args.image_size
    have_warp = importlib.util.find_spec("warp") is not None
    if "warp" in args.backends and not have_warp:
        print("warp: skipped (warp-lang is not installed)")
    tiles = [tuple(int(s) for s in t.split("x")) for t in args.tiles]

    print(
        f"{'envs':>6} | {'backend':<34} | {'renders/s':>12} | {'best':>12} | "
        f"{'ms/batch':>8} | {'tests/px':>8} | {'compile':>7}"
    )
    checked = False
    for num_envs in args.num_envs:
        template, poses = make_poses(m, num_envs, args.pose_sets)
        rows = []  # (name, fn, out_of, tests per pixel or None)
        if "jax" in args.backends:
            fn = renderers.make_batch_renderer(
                m, size, size, num_envs, backend="jax", cameras=CAMERAS
            )
            rows.append(("jax caster", fn, lambda f: f.rgb, None))
        pallas, pallas_args = {}, {}
        if "pallas" in args.backends:
            for tile in tiles:
                for warps in args.warps:
                    pr = render_pallas.PallasRenderer(
                        m, size, size, CAMERAS, tile=tile, num_warps=warps
                    )
                    name = f"pallas {tile[0]}x{tile[1]} w{warps}"
                    pallas[name], pallas_args[name] = pr, (tile, warps)
                    tests = float(jnp.mean(jax.jit(pr.tests_per_tile)(template)))
                    rows.append((name, pr, lambda f: f.rgb, tests))
                    if not args.no_kernel_only:
                        rows.append((name + " kernel only", pr.keys, lambda k: k, tests))
        if "warp" in args.backends and have_warp:
            fn = renderers.make_batch_renderer(
                m, size, size, num_envs, backend="warp", cameras=CAMERAS
            )
            rows.append(("warp renderer", fn, lambda f: f.rgb, None))
        if pallas and not checked:
            n_check = min(num_envs, 256)
            small = jax.tree.map(lambda x, n=n_check: x[:n], template)
            for line in check_pallas(m, size, small, pallas):
                print(line)
            if args.randomize:
                for line in check_randomized(args.randomize, size, n_check, pallas_args):
                    print(line)
            checked = True
        for name, fn, out_of, tests in rows:
            try:
                rate, best, compile_s = time_renderer(
                    fn, out_of, template, poses, args.steps, args.repeats
                )
            except Exception as e:  # keep the other rows
                print(f"{num_envs:>6} | {name:<34} | failed: {type(e).__name__}: {e}")
                continue
            t = f"{tests:8.2f}" if tests is not None else f"{'':>8}"
            print(
                f"{num_envs:>6} | {name:<34} | {rate:>12,.0f} | {best:>12,.0f} | "
                f"{1e3 * num_envs / rate:>8.3f} | {t} | {compile_s:>6.1f}s",
                flush=True,
            )
    print(
        "renders/s: env renders (both cameras) per second, median of the timed scans; "
        "tests/px: geoms tested per pixel after culling (of 14)"
    )


if __name__ == "__main__":
    main()
