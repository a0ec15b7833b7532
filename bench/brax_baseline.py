"""Brax's own PPO, SAC or vision PPO on our task: episodes and wall clock to 95% (issue 17).

Trains `ReachEnv(EnvConfig(brax=True))` (continuous reward, 100-step episodes ending early on
success, Brax's `EpisodeWrapper` for the time limit) with Brax's agent, with MuJoCo Playground
0.2.0's hyperparameters where no flag is given (`DEFAULTS`): `ppo` on the state task
(PandaPickCube's PPO), `sac` on the state task (DM Control's SAC), `vision-ppo` on the two 64x64
cameras and the joints, what the project's `image` and `curl` pipelines see (CartpoleBalance's
vision PPO; frames drawn per env by the JAX ray caster under Brax's vmap, where `train.py`
renders the batch with the Pallas kernel). One JSON line per measurement:

- `ppo`, `vision-ppo`: the training episodes so far and the success rate over the last 1,000 of
  them (what `train.py` prints as `episode/success_rate`), from Brax's own training-metrics log;
  the run stops at the first of Brax's evaluations after that rate reached `--target`.
- `sac`: Brax's SAC logs no training episodes, so only its evaluations (`--num-eval-envs` fresh
  episodes) are shown, and the run goes on to `--num-timesteps` (it returns no policy before).

Wall clock counts from just before `train` (compile included). At the end the last policy is
scored by the project's evaluator (`--eval-episodes` fresh first episodes, deterministic).
`--ours CSV` prints the same figures of a `train.py` run from its `metrics.csv` instead. E.g.:

    python bench/brax_baseline.py --algo ppo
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
from brax.training.agents.ppo import networks_vision as ppo_networks_vision
from brax.training.agents.ppo import train as ppo
from brax.training.agents.sac import networks as sac_networks
from brax.training.agents.sac import train as sac
from flax import linen

from mjx_reach import brax as mjx_brax
from mjx_reach import evaluation
from mjx_reach.env import EnvConfig, ReachEnv
from mjx_reach.vec_env import VecReachEnv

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
        # Only a full window counts, as in train.py's table: the first episodes to end are the
        # short, successful ones.
        if self.reached is None and len(self.recent) == WINDOW and rate >= self.target:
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


def env_config(algo: str) -> EnvConfig:
    """The task each agent trains on: the state task, or the two 64x64 cameras (`image`'s)."""
    if algo == "vision-ppo":
        return EnvConfig(brax=True, render=True)
    return EnvConfig(brax=True)


def score(make_policy, params, args: argparse.Namespace, config: EnvConfig):
    """The policy on `--eval-episodes` fresh first episodes of the project's `VecReachEnv`."""
    policy = make_policy(params, deterministic=True)
    if args.algo == "sac":  # Brax's SAC reads `obs["state"]` as its whole observation

        def policy(obs, key, inner=policy):
            return inner(obs["state"], key)

    vec = VecReachEnv(ReachEnv(config), args.eval_episodes)
    out = jax.jit(evaluation.make_evaluate(vec, policy))(jax.random.key(args.seed))
    return evaluation.summarise([jax.device_get(out)], args.eval_episodes)


def run_brax(args: argparse.Namespace) -> None:
    env = ReachEnv(env_config(args.algo))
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
                success=float(np.mean(tally.recent)) if tally.recent else None,
                wall_s=wall,
            )

    common = dict(
        num_timesteps=args.num_timesteps,
        episode_length=env.config.episode_length,
        num_envs=args.num_envs,
        num_evals=args.num_evals,
        num_eval_envs=args.num_eval_envs,
        batch_size=args.batch_size,
        reward_scaling=args.reward_scaling,
        learning_rate=1e-3,
        seed=args.seed,
        progress_fn=progress,
        wrap_env_fn=mjx_brax.wrap_for_training,
    )
    ppo_common = dict(
        policy_params_fn=keep,
        log_training_metrics=True,
        num_minibatches=args.num_minibatches,
        num_updates_per_batch=8,
        entropy_cost=2e-2,
        num_resets_per_eval=args.num_resets_per_eval,
        **common,
    )
    try:
        if args.algo == "ppo":
            patch_logger(tally)
            ppo.train(
                env,
                network_factory=functools.partial(
                    ppo_networks.make_ppo_networks,
                    policy_hidden_layer_sizes=(32,) * 4,
                    value_hidden_layer_sizes=(256,) * 5,
                ),
                unroll_length=10,
                discounting=0.97,
                normalize_observations=True,
                **ppo_common,
            )
        elif args.algo == "vision-ppo":
            patch_logger(tally)
            ppo.train(
                env,
                network_factory=functools.partial(
                    ppo_networks_vision.make_ppo_networks_vision,
                    policy_hidden_layer_sizes=(128, 64),
                    value_hidden_layer_sizes=(128, 64),
                    cnn_output_channels=(16, 32),
                    cnn_kernel_size=(5, 3),
                    cnn_stride=(2, 2),
                    cnn_activation=linen.elu,
                    cnn_max_pool=True,
                    cnn_global_pool="none",
                    cnn_kernel_init_fn=jax.nn.initializers.orthogonal,
                    cnn_kernel_init_kwargs={"scale": 2**0.5},
                    # What the project's `image` pipeline sees: the cameras and the joints.
                    policy_obs_key="joints",
                    value_obs_key="joints",
                ),
                unroll_length=20,
                discounting=0.99,
                normalize_observations=False,
                max_grad_norm=1.0,
                clipping_epsilon=0.3,
                **ppo_common,
            )
        else:
            make_policy, params, _ = sac.train(
                mjx_brax.StateObsWrapper(env),
                network_factory=functools.partial(
                    sac_networks.make_sac_networks, q_network_layer_norm=True
                ),
                grad_updates_per_step=args.sac_updates_per_step,
                discounting=0.99,
                normalize_observations=True,
                min_replay_size=args.min_replay_size,
                max_replay_size=min(4 * 2**20, args.num_timesteps),
                **common,
            )
            latest.update(step=args.num_timesteps, make_policy=make_policy, params=params)
    except Stop:
        pass
    total = time.perf_counter() - start
    result = score(latest["make_policy"], latest["params"], args, env.config)
    episodes, steps, wall = tally.reached or (None, None, None)
    emit(
        event="done",
        algo=f"brax-{args.algo}",
        device=str(jax.devices()[0].device_kind),
        target=args.target,
        episodes_to_target=episodes,
        env_steps_to_target=steps,
        wall_s_to_target=wall,
        training_episodes=tally.episodes if args.algo != "sac" else None,
        wall_s_total=total,
        last_policy_env_steps=latest["step"],
        project_eval_success=result.success_rate,
        project_eval_final_distance=result.mean_final_distance,
    )


def report_ours(path: str, target: float) -> None:
    """The first row of a `train.py` `metrics.csv` at `target`, and its last row."""
    with open(path) as f:
        rows = list(csv.DictReader(f))
    # The epochs' rows; the greedy evaluations at the end of a run (and of each part of a resumed
    # one) are rows of their own: the last is the final policy's.
    evals = [float(r["eval/success_rate"]) for r in rows if r.get("eval/success_rate")]
    greedy = evals[-1] if evals else None
    rows = [r for r in rows if r.get("episode/success_rate")]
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
        greedy_eval_success=greedy,
    )


# Playground 0.2.0's settings where a flag is not given: PandaPickCube's PPO, DM Control's SAC,
# CartpoleBalance's vision PPO (the only vision config it ships).
DEFAULTS = {
    "ppo": dict(
        num_timesteps=20_000_000,
        num_envs=2048,
        batch_size=512,
        num_minibatches=32,
        # PandaPickCube's 10 resets per eval reset every env after each training step (80 steps
        # per env), before our 100-step limit: no timeout is ever counted, so the training
        # success counts only successes (measured: 1.0 from the first 25 episodes on). Without
        # resets each env replays its first ball (docs/BRAX.md).
        num_evals=40,
        num_eval_envs=128,
        num_resets_per_eval=0,
    ),
    "sac": dict(
        num_timesteps=2_000_000, num_envs=128, batch_size=512, num_evals=20, num_eval_envs=128
    ),
    "vision-ppo": dict(
        num_timesteps=5_000_000,
        num_envs=1024,
        batch_size=256,
        num_minibatches=8,
        num_evals=20,
        num_eval_envs=32,
        num_resets_per_eval=0,
    ),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=tuple(DEFAULTS), default="ppo")
    parser.add_argument("--target", type=float, default=0.95)
    parser.add_argument("--num-timesteps", type=int)
    parser.add_argument("--num-envs", type=int)
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--num-minibatches", type=int, help="ppo, vision-ppo")
    parser.add_argument("--num-evals", type=int)
    parser.add_argument("--num-eval-envs", type=int)
    parser.add_argument("--num-resets-per-eval", type=int, help="ppo: new balls (docs/BRAX.md)")
    parser.add_argument("--min-replay-size", type=int, default=8_192, help="sac")
    parser.add_argument("--sac-updates-per-step", type=int, default=8)
    parser.add_argument("--reward-scaling", type=float, default=1.0)
    parser.add_argument("--eval-episodes", type=int, default=1_000, help="project evaluator")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ours", metavar="CSV", help="report a train.py run's metrics.csv")
    args = parser.parse_args()
    if args.ours:
        report_ours(args.ours, args.target)
        return
    for name, value in DEFAULTS[args.algo].items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    run_brax(args)


if __name__ == "__main__":
    main()
