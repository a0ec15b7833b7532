"""Why a run's greedy policy succeeds less often than its sampled one: both act on the same fresh
episodes, and the failures are measured.

    python bench/greedy_gap.py runs/state --episodes 1000

Success is checked at the end of each 0.05 s control step, and at full joint speed the tip moves
several cm in one step, about the ball's 5 cm diameter. So for every failed episode this prints
its closest approach at a control step, the tip's speed there (m per control step), and whether
the straight segment between two consecutive tip positions passed within the radius (the tip
went through the ball between two checks: a straight-line stand-in for the 5 physics substeps'
curved path). One seed (`--seed-index`) of a run of any pipeline: the tip and the ball are in
every pipeline's env observation, whatever its learner reads.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjx_reach import commands, runs, sac, sharding, training
from mjx_reach.evaluation import EVAL_SEED
from mjx_reach.vec_env import reset_by_step


def rollout(trainer: training.Trainer, agent: sac.SACState, episodes: int, greedy: bool):
    """(T + 1, episodes, 3) tip and ball positions of each env's first episode (held after it
    ends), and (T, episodes) whether that episode was still running before each step."""
    vec = trainer.make_vec(episodes)
    policy = sac.make_policy(agent, trainer.pipeline.obs_keys, deterministic=greedy)
    length = trainer.env_config.episode_length

    def run(key: jax.Array):
        act_key = jax.random.fold_in(key, 1)

        def step(carry, t):
            state, ended = carry
            action, _ = policy(state.obs, jax.random.fold_in(act_key, t))
            nxt = vec.step(state, action)
            # The step that resets (t = -1) and the steps after an episode ended are not kept.
            live = ~ended & (t >= 0)
            ended = ended | ((nxt.done > 0) & (t >= 0))
            return (nxt, ended), (nxt.obs["tip"], nxt.obs["target"], live)

        state = reset_by_step(vec, key)
        init = (state, jnp.zeros((episodes,), bool))
        _, (tip, ball, live) = jax.lax.scan(step, init, jnp.arange(-1, length))
        return tip, ball, live

    return jax.jit(run)(jax.random.key(EVAL_SEED))


def gap_figures(tip: np.ndarray, ball: np.ndarray, live: np.ndarray, radius: float) -> dict:
    """Success, and for the failures their closest approach, speed there and segment misses.
    `tip`, `ball`: (T + 1, N, 3) from the reset on; `live`: (T + 1, N), the reset's row False."""
    distance = np.linalg.norm(tip - ball, axis=-1)  # (T + 1, N)
    at_steps = np.where(live, distance, np.inf)
    success = (at_steps < radius).any(axis=0)
    # Segment from the tip before a step to after it, against the ball (fixed in an episode).
    start, end = tip[:-1], tip[1:]
    direction = end - start
    t = np.einsum("tni,tni->tn", ball[1:] - start, direction)
    t = np.clip(t / np.maximum(np.einsum("tni,tni->tn", direction, direction), 1e-12), 0.0, 1.0)
    closest = np.linalg.norm(start + t[..., None] * direction - ball[1:], axis=-1)
    through = ((closest < radius) & live[1:]).any(axis=0)
    speed = np.linalg.norm(direction, axis=-1)  # m per control step
    failed = ~success
    nearest = np.argmin(at_steps, axis=0)
    near_speed = speed[np.clip(nearest - 1, 0, None), np.arange(tip.shape[1])]
    figures = {"success": float(success.mean()), "failures": int(failed.sum())}
    if failed.any():
        figures.update(
            closest_median_m=float(np.median(at_steps.min(axis=0)[failed])),
            closest_under_2r=float((at_steps.min(axis=0)[failed] < 2 * radius).mean()),
            speed_at_closest_median=float(np.median(near_speed[failed])),
            went_through=float(through[failed].mean()),
        )
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a train.py run directory")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed-index", type=int, default=0, help="which seed of the run")
    args = parser.parse_args()
    ckpt_dir, config, trainer = commands.read_run(args.run, None)
    trainer = runs.on_this_backend(trainer)
    mesh = sharding.make_mesh(1)
    shapes, layout = runs.state_layout(trainer, mesh)
    state, step = runs.restore_run(ckpt_dir, trainer, config, None, layout, shapes)
    agent = training.select_seed(state.agent, args.seed_index)
    one = dataclasses.replace(trainer, config=dataclasses.replace(trainer.config, seeds=1))
    radius = trainer.env_config.success_radius
    print(f"{ckpt_dir} (epoch {step}), seed index {args.seed_index}, {args.episodes} episodes:")
    for greedy in (True, False):
        tip, ball, live = jax.device_get(rollout(one, agent, args.episodes, greedy))
        live = np.concatenate([np.zeros_like(live[:1]), live[1:]])  # the reset's row
        f = gap_figures(np.asarray(tip), np.asarray(ball), np.asarray(live), radius)
        line = f"  {'greedy ' if greedy else 'sampled'}: success {f['success']:.1%}"
        if f["failures"]:
            line += (
                f"; of its {f['failures']} failures: closest approach median "
                f"{100 * f['closest_median_m']:.1f} cm ({f['closest_under_2r']:.0%} within 2x the "
                f"radius), tip speed there median {100 * f['speed_at_closest_median']:.1f} cm per "
                f"step, {f['went_through']:.0%} passed within the radius between two steps"
            )
        print(line, flush=True)


if __name__ == "__main__":
    main()
