"""Run the scripted expert on a batch of rendered envs: save one episode's cameras, print speed.

python demo.py                      # 16 envs on the CPU, writes demo.png
python demo.py --num-envs 4096      # on a GPU
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np
from PIL import Image

from mjx_reach import expert
from mjx_reach.env import EnvConfig, ReachEnv


def frames_strip(pixels: np.ndarray, steps: list[int], scale: int) -> Image.Image:
    """(T, C, H, W, 3) frames of one env -> rows of cameras, columns of the given steps."""
    rows = [np.concatenate([pixels[t, cam] for t in steps], axis=1) for cam in range(2)]
    image = np.concatenate(rows, axis=0)
    return Image.fromarray(image).resize(
        (image.shape[1] * scale, image.shape[0] * scale), Image.NEAREST
    )


def shown_episode(reached: np.ndarray, to_reach: np.ndarray, steps: int) -> tuple[int, int]:
    """The env whose first episode to show and its last frame: the reach of median length, up
    to the frame where the tip is at the ball (a ball sampled near the tip is reached in a few
    steps, and a strip of those shows no reach); env 0's whole episode if none reached.

    Args:
        reached, to_reach: (B,) of `expert.first_episode_stats`.
        steps: frames recorded per env.
    """
    if not reached.any():
        return 0, steps - 1
    hits = np.flatnonzero(reached)
    env = int(hits[np.argsort(to_reach[hits], kind="stable")[len(hits) // 2]])
    # Frame t is the state before action t, so the reached state is frame `to_reach`.
    return env, min(int(to_reach[env]), steps - 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=16, help="envs stepped together")
    parser.add_argument("--image-size", type=int, default=64, help="camera frame height/width")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("demo.png"), help="PNG to write")
    args = parser.parse_args()
    if args.num_envs < 1:
        parser.error(f"--num-envs must be >= 1, got {args.num_envs}")
    if args.out.exists() and not args.out.is_file():
        parser.error(f"--out {args.out} exists and is not a file")

    device = jax.devices()[0]
    print(f"jax {jax.__version__} on {device.platform} ({device.device_kind})")
    config = EnvConfig(render=True, image_size=args.image_size)
    env = ReachEnv(config)
    steps = config.episode_length
    run = expert.make_rollout(env, args.num_envs, steps)

    start = time.perf_counter()
    jax.block_until_ready(run(jax.random.key(args.seed)))
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    _, traj = jax.block_until_ready(run(jax.random.key(args.seed + 1)))
    elapsed = time.perf_counter() - start

    reached, to_reach = expert.first_episode_stats(traj)
    reached, to_reach = np.asarray(reached), np.asarray(to_reach)
    env, last = shown_episode(reached, to_reach, steps)
    pixels = np.asarray(traj.obs["pixels"][:, env])  # (T, C, H, W, 3)
    shown = sorted({int(t) for t in np.linspace(0, last, min(6, last + 1)).round()})
    frames_strip(pixels, shown, max(1, 256 // args.image_size)).save(args.out)

    rate = args.num_envs * steps / elapsed
    print(f"expert: {reached.mean():.1%} of {args.num_envs} episodes reached the ball", end="")
    if reached.any():
        print(f", in {to_reach[reached].mean():.1f} steps on average")
    else:
        print()
    print(
        f"throughput: {rate:,.0f} env steps/s (physics + 2 cameras {args.image_size}x"
        f"{args.image_size} + expert), compile {compile_s:.1f} s"
    )
    how = f"reached in {to_reach[env]} steps, the median" if reached[env] else "no env reached"
    print(
        f"wrote {args.out}: front (top) and wrist (bottom) cameras of env {env} ({how}) at steps "
        f"{shown}"
    )


if __name__ == "__main__":
    main()
