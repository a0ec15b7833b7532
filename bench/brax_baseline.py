"""Brax's own PPO or SAC on the state task: episodes and wall clock to 95% success (issue 17).

Trains `ReachEnv(EnvConfig(brax=True))` (continuous reward, 100-step episodes ending early on
success, Brax's `EpisodeWrapper` for the time limit) with Brax's agent, hyperparameters as
MuJoCo Playground 0.2.0's for PandaPickCube (`--algo ppo`: `manipulation_params.py`) or its DM
Control SAC defaults (`--algo sac`), and prints one JSON line per measurement:

- `ppo`: the training episodes so far and the success rate over the last 1,000 of them (what
  `train.py` prints as `episode/success_rate`), from Brax's own training-metrics log; the run
  stops at the first Brax evaluation after that rate reached `--target`.
- `sac`: Brax's SAC logs no training episodes, so only its evaluation (`--num-eval-envs` fresh
  episodes) is shown, and the run goes on to `--num-timesteps` (it returns no policy before).

Wall clock counts from just before `train` (compile included). At the end the last policy is
scored by the project's evaluator (`--eval-episodes` fresh episodes, deterministic).
`--ours CSV` prints the same figures of a `train.py` run from its `metrics.csv` instead. Run,
e.g. on one GPU:

    python bench/brax_baseline.py --algo ppo
    python bench/brax_baseline.py --algo sac
    python train.py --num-envs 64 --episodes 3000 --updates-per-step 64 --logdir /tmp/ours
    python bench/brax_baseline.py --ours /tmp/ours/metrics.csv
"""

from __future__ import annotations

import argparse
import collections
import csv
import functools
import json
import time

import jax
import numpy as np
from brax.training import logger as brax_logger
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo
from brax.training.agents.sac import networks as sac_networks
from brax.training.agents.sac import train as sac

from mjx_reach import brax as mjx_brax
from mjx_reach import evaluation
from mjx_reach.env import EnvConfig, ReachEnv, VecReachEnv

WINDOW = 1_000  # train.py's success window


def emit(**fields) -> None:
    print(json.dumps(fields), flush=True)


class Stop(Exception):
    """Raised between Brax's epochs once the target is reached."""


class Tally:
    """Training episodes and the success rate of the last `WINDOW`, fed by Brax's PPO through its
    episode-metrics logger (the one `log_training_metrics` uses)."""

    def __init__(self, target: float, start: float):
        self.target, self.start = target, start
        self.episodes = 0
        self.recent = collections.deque(maxlen=WINDOW)
        self.reached = None  # (episodes, env steps, wall clock) at the first crossing

    def add(self, episode_metrics, dones, env_steps: int) -> None:
        done = np.asarray(dones).astype(bool)
        self.episodes += int(done.sum())
        self.recent.extend(np.asarray(episode_metrics["success"])[done].tolist())
        rate = float(np.mean(self.recent)) if self.recent else 0.0
        if self.reached is None and rate >= self.target:
            self.reached = (self.episodes, env_steps, time.perf_counter() - self.start)
            emit(
                event="target",
                episodes=self.episodes,
                env_steps=env_steps,
                success=rate,
                wall_s=self.reached[2],
            )


def patch_logger(tally: Tally) -> None:
    """Brax's PPO builds its `EpisodeMetricsLogger` inside `train`: this one also feeds `tally`."""

    class Logger(brax_logger.EpisodeMetricsLogger):
        def update_episode_metrics(self, episode_metrics, dones, train_metrics):
            super().update_episode_metrics(episode_metrics, dones, train_metrics)
            tally.add(episode_metrics, dones, int(self._num_steps))

    brax_logger.EpisodeMetricsLogger = Logger


def score(make_policy, params, flat: bool, episodes: int, seed: int) -> evaluation.EvalResult:
    """The policy on `episodes` fresh episodes of the project's `VecReachEnv`."""
    policy = make_policy(params, deterministic=True)
    if flat:  # Brax's SAC reads `obs["state"]` as its whole observation

        def policy(obs, key, inner=policy):
            return inner(obs["state"], key)

    vec = VecReachEnv(ReachEnv(EnvConfig()), episodes)
    out = jax.jit(evaluation.make_evaluate(vec, policy))(jax.random.key(seed))
    return evaluation.summarise([jax.device_get(out)], episodes)


def run_brax(args: argparse.Namespace) -> None:
    env = ReachEnv(EnvConfig(brax=True))
    start = time.perf_counter()
    tally = Tally(args.target, start)
    latest = {}

    def keep(step, make_policy, params):  # PPO's `policy_params_fn`, after each epoch
        latest.update(step=step, make_policy=make_policy, params=params)
        if tally.reached is not None:
            raise Stop

    def progress(step, metrics):
        wall = time.perf_counter() - start
        if "eval/episode_success" in metrics:
            success = float(metrics["eval/episode_success"])
            emit(event="eval", env_steps=step, eval_success=success, wall_s=wall)
            if args.algo == "sac" and success >= args.target and tally.reached is None:
                tally.reached = (None, step, wall)
        elif "episode/success" in metrics:
            emit(
                event="train",
                env_steps=step,
                episodes=tally.episodes,
                success=float(np.mean(tally.recent)),
                wall_s=wall,
            )

    common = dict(
        num_timesteps=args.num_timesteps,
        episode_length=env.config.episode_length,
        num_envs=args.num_envs,
        num_evals=args.num_evals,
        num_eval_envs=args.num_eval_envs,
        normalize_observations=True,
        seed=args.seed,
        progress_fn=progress,
    )
    try:
        if args.algo == "ppo":
            patch_logger(tally)
            ppo.train(
                env,
                wrap_env_fn=mjx_brax.wrap_for_training,
                network_factory=functools.partial(
                    ppo_networks.make_ppo_networks,
                    policy_hidden_layer_sizes=(32,) * 4,
                    value_hidden_layer_sizes=(256,) * 5,
                ),
                policy_params_fn=keep,
                batch_size=args.batch_size,
                num_minibatches=args.num_minibatches,
                unroll_length=10,
                num_updates_per_batch=8,
                learning_rate=1e-3,
                entropy_cost=2e-2,
                discounting=0.97,
                reward_scaling=args.reward_scaling,
                log_training_metrics=True,
                num_resets_per_eval=args.num_resets_per_eval,
                **common,
            )
        else:
            make_policy, params, _ = sac.train(
                mjx_brax.StateObsWrapper(env),
                wrap_env_fn=mjx_brax.wrap_for_training,
                network_factory=functools.partial(
                    sac_networks.make_sac_networks, q_network_layer_norm=True
                ),
                batch_size=args.batch_size,
                grad_updates_per_step=args.sac_updates_per_step,
                learning_rate=1e-3,
                discounting=0.99,
                reward_scaling=args.reward_scaling,
                min_replay_size=args.min_replay_size,
                max_replay_size=4 * 2**20,
                **common,
            )
            latest.update(step=args.num_timesteps, make_policy=make_policy, params=params)
    except Stop:
        pass
    total = time.perf_counter() - start
    flat = args.algo == "sac"
    result = score(latest["make_policy"], latest["params"], flat, args.eval_episodes, args.seed)
    episodes, steps, wall = tally.reached or (None, None, None)
    emit(
        event="done",
        algo=f"brax-{args.algo}",
        device=str(jax.devices()[0].device_kind),
        target=args.target,
        episodes_to_target=episodes,
        env_steps_to_target=steps,
        wall_s_to_target=wall,
        training_episodes=tally.episodes if args.algo == "ppo" else None,
        wall_s_total=total,
        last_policy_env_steps=latest["step"],
        project_eval_success=result.success_rate,
        project_eval_final_distance=result.mean_final_distance,
    )


def report_ours(path: str, target: float) -> None:
    """The first row of a `train.py` `metrics.csv` at `target`, and its last row."""
    with open(path) as f:
        rows = list(csv.DictReader(f))
    hit = next((r for r in rows if float(r["episode/success_rate"]) >= target), None)

    def figures(row):
        if row is None:
            return None
        keys = ("episodes", "env_steps", "episode/success_rate", "perf/wall_clock_s")
        return {k: float(row[k]) for k in keys}

    emit(
        event="done",
        algo="mjx_reach-sac",
        target=target,
        at_target=figures(hit),
        last=figures(rows[-1]),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=("ppo", "sac"), default="ppo")
    parser.add_argument("--target", type=float, default=0.95)
    parser.add_argument("--num-timesteps", type=int, default=None, help="20M (ppo), 2M (sac)")
    parser.add_argument("--num-envs", type=int, default=None, help="2048 (ppo), 128 (sac)")
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--num-minibatches", type=int, default=32, help="ppo")
    parser.add_argument("--min-replay-size", type=int, default=8_192, help="sac")
    parser.add_argument("--num-evals", type=int, default=40)
    parser.add_argument("--num-eval-envs", type=int, default=128)
    parser.add_argument("--reward-scaling", type=float, default=1.0)
    parser.add_argument(
        "--num-resets-per-eval", type=int, default=10, help="ppo: new balls (docs/BRAX.md)"
    )
    parser.add_argument("--sac-updates-per-step", type=int, default=8)
    parser.add_argument("--eval-episodes", type=int, default=1_000, help="project evaluator")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ours", metavar="CSV", help="report a train.py run's metrics.csv")
    args = parser.parse_args()
    if args.ours:
        report_ours(args.ours, args.target)
        return
    ppo_run = args.algo == "ppo"
    if args.num_timesteps is None:
        args.num_timesteps = 20_000_000 if ppo_run else 2_000_000
    if args.num_envs is None:
        args.num_envs = 2048 if ppo_run else 128
    run_brax(args)


if __name__ == "__main__":
    main()
