"""Success rate of the scripted expert over 1,000 targets of the default target box.

One batched episode of `--num-envs` envs (one target each) from `EnvConfig()`; prints the share
of first episodes that reach the ball within the episode, the mean and worst steps to success,
and the box cells of any misses; with `--aim ray`, also how long the balls' camera rays run
inside the target box (the depth the pixel pipeline cannot see). Run:
`python bench/expert_success.py [--num-envs 1000] [--aim ray]` (`ray`: the pixel pipeline's
demonstrator, sweeping the camera ray through the ball).
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from mjx_reach import expert
from mjx_reach.env import EnvConfig, ReachEnv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise-scale", type=float, default=0.0)
    parser.add_argument("--aim", choices=("ball", "ray"), default="ball")
    args = parser.parse_args()

    cfg = EnvConfig()
    env = ReachEnv(cfg)
    run = expert.make_rollout(
        env, args.num_envs, cfg.episode_length, expert.ExpertConfig(aim=args.aim)
    )
    start = time.perf_counter()
    _, traj = jax.block_until_ready(run(jax.random.key(args.seed), args.noise_scale))
    elapsed = time.perf_counter() - start

    reached, steps = (np.asarray(x) for x in expert.first_episode_stats(traj))
    targets = np.asarray(traj.obs["target"][0])  # (N, 3): each env's first target
    print(
        f"expert success {reached.mean():.4f} ({reached.sum()}/{reached.size} targets, "
        f"box {cfg.target_low} - {cfg.target_high}, noise {args.noise_scale}, aim {args.aim})"
    )
    if reached.any():
        hit = steps[reached]
        print(
            f"steps to success: mean {hit.mean():.2f}, median {np.median(hit):.0f}, "
            f"p99 {np.percentile(hit, 99):.0f}, max {hit.max()} (of {cfg.episode_length}); "
            f"mean time {hit.mean() * cfg.n_substeps * env.mj_model.opt.timestep:.2f} s"
        )
    if args.aim == "ray":
        # The depth the pixel observation leaves open: the ball's ray inside the target box.
        _, near, far = expert.ray_span(
            expert.camera_position(env),
            targets,
            np.asarray(cfg.target_low),
            np.asarray(cfg.target_high),
        )
        span = np.asarray(far - near)
        print(
            f"ray inside the target box: median {np.median(span):.3f} m, mean {span.mean():.3f} "
            f"m, max {span.max():.3f} m (success radius {cfg.success_radius} m)"
        )
    for target in targets[~reached]:
        print(f"  missed target {np.round(target, 3).tolist()}")
    print(f"rollout incl. compile: {elapsed:.1f} s on {jax.devices()[0].platform}")


if __name__ == "__main__":
    main()
