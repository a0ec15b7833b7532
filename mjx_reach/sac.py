"""Soft Actor-Critic with automatic temperature (Haarnoja et al. 2018, "SAC: algorithms and
applications"), the paper's agent, as pure functions over a `SACState` pytree.

Per gradient step (several per env step, scanned with `jax.lax.scan`):

    critic:      y = r + gamma * (1 - terminal) * (min_i Q'_i(s', a') - alpha * log pi(a'|s')),
                 a' ~ pi(.|s');  L_Q = sum_i mean_b (Q_i(s, a) - y)^2
    actor:       L_pi = mean_b (alpha * log pi(a|s) - min_i Q_i(s, a)),  a ~ pi(.|s) (reparam.)
    temperature: L_alpha = -mean_b log_alpha * sg(log pi(a|s) + target_entropy)
    target:      theta' <- tau * theta + (1 - tau) * theta'

`gradient_step` is that step. `encode_once_step` is the same step for a critic-owned pixel
encoder with each observation batch encoded once (DrQ-v2's order, and room for an auxiliary loss
on the features: CURL's joint update).

`terminal` is 1 only at true terminal states; a timeout is not terminal, so the target bootstraps
through it. Batches may carry a `mask` (1 = use this sample): every mean above is then the
mask-weighted mean, and a `discount` (an n-step return's gamma^n, `SACConfig.n_step`) that
takes gamma's place in y.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjx_reach import networks

Batch = Mapping[str, Any]
"""`obs` and `next_obs` (dicts of (B, ...)), `action` (B, A), `reward` (B,), `terminal` (B,),
optional `mask` and `discount` (B,). `update` takes the same with a leading G axis: (G, B, ...)."""
Metrics = dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters. The default is tuned for many envs on a GPU; `paper()` is the table.

    The default (lr 3e-4, batch 512, 256x256 MLPs, LayerNorm critics, 16 updates per env step)
    follows what works for SAC at scale (Brax SAC, RLPD): with hundreds of envs per step, large
    batches and several scanned updates keep the accelerator busy while the replay ratio
    `updates_per_step * batch_size / num_envs` stays moderate, and LayerNorm keeps critics stable
    at a high update ratio (RLPD). The paper's lr of 5e-3 is tuned for batch 32 on one env; it is
    too aggressive for big batches. gamma 0.97 (horizon ~33 control steps, 1.7 s) sits between
    the paper's 0.95 and the usual 0.99: long enough for a reach of one episode (100 steps), short
    enough to keep the +100 success bonus from dominating the value scale. These are starting
    points to be checked by the learning benchmark, not measured optima.
    """

    gamma: float = 0.97
    """Discount factor."""
    n_step: int = 1
    """Steps of reward summed before bootstrapping (`replay.sample`'s n-step return; DrQ-v2
    takes 3): the target is r_t + ... + gamma^(n-1) r_{t+n-1} + gamma^n V(s_{t+n}), cut at an
    episode's end. 1: SAC's one-step target (on `state`, 3 and 5 learned no better:
    docs/RESULTS.md)."""
    tau: float = 0.005
    """Target network update ratio (Polyak step size)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critic."""
    alpha_lr: float = 1e-4
    """Adam learning rate of log(alpha)."""
    init_alpha: float = 0.2
    """Initial temperature alpha."""
    autotune_alpha: bool = True
    """Learn alpha towards `target_entropy`; False keeps alpha at `init_alpha`."""
    backup_entropy: bool = True
    """Keep the entropy bonus -alpha log pi(a'|s') in the critic target (the SAC paper's soft
    value). False (RLPD's option) backs up min Q' alone: with a sparse reward and termination on
    success the bonus makes ending an episode look like a loss, so the agent learns to avoid it."""
    target_entropy: float | None = None
    """Entropy target of the temperature loss; None means -|A| (the SAC paper's heuristic)."""
    batch_size: int = 512
    """Transitions per gradient step (B)."""
    updates_per_step: int = 16
    """Gradient steps per env step (G); `update` scans over a (G, B, ...) batch."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (over all envs)."""
    min_replay_size: int = 10_000
    """Transitions collected before the first update."""
    actor_hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the actor MLP."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of each critic MLP."""
    critic_layer_norm: bool = True
    """LayerNorm in the critic MLPs."""
    actor_layer_norm: bool = False
    """LayerNorm in the actor MLP."""
    num_qs: int = 2
    """Critics in the vmapped ensemble; the target and the actor use their minimum."""
    log_std_min: float = -5.0
    """Lower end of the actor's log standard deviation (pre-tanh)."""
    log_std_max: float = 2.0
    """Upper end of the actor's log standard deviation (pre-tanh)."""
    max_grad_norm: float | None = None
    """Clip every gradient to this global norm; None: no clipping."""
    share_encoder: bool = False
    """The actor uses the critic's encoder params (copied before each actor step) and does not
    train them (DrQ/CURL); needs an encoder with params and an actor with `detach_encoder`."""
    bc_weight: float = 0.0
    """Behaviour cloning on the batch's demo rows (`batch["demo"]`), TD3+BC's way (Fujimoto & Gu
    2021): the actor loss adds `bc_weight * sg(mean |min Q|) * mean ||a - a_demo||^2`, so the
    weight is free of the reward's scale. 0: off. Cloning lowers the policy's entropy, so set
    `target_entropy` below it (the pixel recipe: -18), or alpha climbs against the gap."""

    @classmethod
    def paper(cls, **overrides: Any) -> SACConfig:
        """The paper's table: gamma 0.95, tau 0.005, lr 5e-3 (actor, critic), 1e-4 (alpha),
        alpha0 0.2, buffer 1e5, batch 32, one update per step. The table gives no network size:
        256x256 without LayerNorm (the SAC paper's) is assumed."""
        values = dict(
            gamma=0.95,
            tau=0.005,
            actor_lr=5e-3,
            critic_lr=5e-3,
            alpha_lr=1e-4,
            init_alpha=0.2,
            batch_size=32,
            updates_per_step=1,
            buffer_size=100_000,
            min_replay_size=1_000,
            critic_layer_norm=False,
        )
        values.update(overrides)
        return cls(**values)


@struct.dataclass
class SACState:
    """Everything SAC learns, as plain arrays, plus static networks and config.

    The networks are stored as Linen modules (static; modules with equal fields are equal), and
    the optimizers are rebuilt from `config`, so two states made by separate `init` calls share
    one treedef: a jitted `update` does not retrace for a restored or re-created state.
    """

    actor_params: Any
    critic_params: Any
    """Twin critic; leaves under `"qs"` have a leading axis of `num_qs`."""
    target_critic_params: Any
    log_alpha: jax.Array
    """log(temperature), a float32 scalar."""
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    step: jax.Array
    """Gradient steps taken (int32)."""
    config: SACConfig = struct.field(pytree_node=False)
    actor: networks.Actor = struct.field(pytree_node=False)
    critic: networks.DoubleCritic = struct.field(pytree_node=False)

    @property
    def alpha(self) -> jax.Array:
        """The temperature exp(log_alpha)."""
        return jnp.exp(self.log_alpha)

    @property
    def target_entropy(self) -> float:
        """`config.target_entropy`, or -|A| when it is None."""
        if self.config.target_entropy is None:
            return -float(self.actor.action_size)
        return self.config.target_entropy


def _adam(lr: float, max_grad_norm: float | None) -> optax.GradientTransformation:
    if max_grad_norm is None:
        return optax.adam(lr)
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(lr))


def make_optimizers(
    cfg: SACConfig,
) -> tuple[
    optax.GradientTransformation, optax.GradientTransformation, optax.GradientTransformation
]:
    """Adam for the actor, the critic and log(alpha), built from `cfg` alone."""
    return (
        _adam(cfg.actor_lr, cfg.max_grad_norm),
        _adam(cfg.critic_lr, cfg.max_grad_norm),
        optax.adam(cfg.alpha_lr),
    )


def make_networks(
    action_size: int,
    cfg: SACConfig,
    encoder: nn.Module | None = None,
    critic_encoder: nn.Module | None = None,
) -> tuple[networks.Actor, networks.DoubleCritic]:
    """Actor and twin critic; `encoder` (obs dict -> (B, F)) is cloned into each, None: state;
    `critic_encoder`, if given, is the critic's instead (an asymmetric actor-critic)."""
    critic_encoder = encoder if critic_encoder is None else critic_encoder
    actor = networks.Actor(
        action_size=action_size,
        hidden_sizes=cfg.actor_hidden,
        encoder=None if encoder is None else encoder.clone(),
        detach_encoder=cfg.share_encoder,
        use_layer_norm=cfg.actor_layer_norm,
        log_std_min=cfg.log_std_min,
        log_std_max=cfg.log_std_max,
    )
    critic = networks.DoubleCritic(
        hidden_sizes=cfg.critic_hidden,
        num_qs=cfg.num_qs,
        encoder=None if critic_encoder is None else critic_encoder.clone(),
        use_layer_norm=cfg.critic_layer_norm,
    )
    return actor, critic


def init(
    key: jax.Array,
    obs_example: Mapping[str, jax.Array],
    action_size: int,
    cfg: SACConfig = SACConfig(),
    encoder: nn.Module | None = None,
    critic_encoder: nn.Module | None = None,
) -> SACState:
    """Fresh SAC state.

    Args:
        key: PRNG key.
        obs_example: observation dict with a leading batch axis (any size); only shapes count.
        action_size: |A|; actions live in [-1, 1].
        cfg: hyperparameters.
        encoder: obs dict -> (B, F) features; None: `ConcatEncoder` of `joints` and `target`.
        critic_encoder: the critic's, if not `encoder` (an asymmetric actor-critic's state encoder).
    """
    actor, critic = make_networks(action_size, cfg, encoder, critic_encoder)
    actor_key, critic_key = jax.random.split(key)
    batch = jax.tree.leaves(obs_example)[0].shape[0]
    action = jnp.zeros((batch, action_size), jnp.float32)
    actor_params = actor.init(actor_key, obs_example)["params"]
    critic_params = critic.init(critic_key, obs_example, action)["params"]
    if cfg.share_encoder:
        actor_params = _with_critic_encoder(actor_params, critic_params)
    log_alpha = jnp.asarray(jnp.log(cfg.init_alpha), jnp.float32)
    actor_tx, critic_tx, alpha_tx = make_optimizers(cfg)
    return SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        log_alpha=log_alpha,
        actor_opt_state=actor_tx.init(actor_params),
        critic_opt_state=critic_tx.init(critic_params),
        alpha_opt_state=alpha_tx.init(log_alpha),
        step=jnp.zeros((), jnp.int32),
        config=cfg,
        actor=actor,
        critic=critic,
    )


def _with_critic_encoder(actor_params: Any, critic_params: Any) -> Any:
    if "encoder" not in critic_params:
        return actor_params
    return {**actor_params, "encoder": critic_params["encoder"]}


def _masked_mean(x: jax.Array, mask: jax.Array | None) -> jax.Array:
    if mask is None:
        return jnp.mean(x)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def _policy(
    state: SACState, actor_params: Any, obs: Any, key: jax.Array, features: jax.Array | None = None
):
    mean, log_std = state.actor.apply({"params": actor_params}, obs, features)
    return networks.sample_tanh_gaussian(key, mean, log_std)


def soft_target(
    state: SACState, batch: Batch, key: jax.Array, next_features: jax.Array | None = None
) -> jax.Array:
    """Critic target y (B,) = r + gamma (1 - terminal) (min_i Q'_i(s', a') - alpha log pi(a'|s')).

    `key` draws a' ~ pi(.|s') with the current actor; the result carries no gradient.
    `next_features`: the online encoder's features of s', read by the actor and by the target
    heads in place of their own encoders (DrQ-v2's target; `encode_once_step`).
    """
    next_action, next_log_prob = _policy(
        state, state.actor_params, batch["next_obs"], key, next_features
    )
    next_q = state.critic.apply(
        {"params": state.target_critic_params}, batch["next_obs"], next_action, next_features
    )  # (num_qs, B)
    alpha = state.alpha
    soft_value = jnp.min(next_q, axis=0)
    if state.config.backup_entropy:
        soft_value = soft_value - alpha * next_log_prob
    not_terminal = 1.0 - batch["terminal"].astype(jnp.float32)
    discount = batch.get("discount", state.config.gamma)  # gamma^m of an m-step return
    y = batch["reward"].astype(jnp.float32) + discount * not_terminal * soft_value
    return jax.lax.stop_gradient(y)


def critic_loss(
    critic_params: Any,
    state: SACState,
    batch: Batch,
    key: jax.Array,
    features: jax.Array | None = None,
    next_features: jax.Array | None = None,
) -> tuple[jax.Array, Metrics]:
    """Sum over critics of the (masked) mean squared error to `soft_target`; `features` and
    `next_features` are encodings of `obs` and `next_obs` made by the caller (None: encode)."""
    y = soft_target(state, batch, key, next_features)
    q = state.critic.apply({"params": critic_params}, batch["obs"], batch["action"], features)
    mask = batch.get("mask")
    loss = sum(_masked_mean((q_i - y) ** 2, mask) for q_i in q)
    return loss, {
        "train/critic_loss": loss,
        "train/q_mean": _masked_mean(jnp.mean(q, axis=0), mask),
        "train/target_q_mean": _masked_mean(y, mask),
    }


def actor_loss(
    actor_params: Any,
    state: SACState,
    batch: Batch,
    key: jax.Array,
    features: jax.Array | None = None,
) -> tuple[jax.Array, tuple[Metrics, jax.Array]]:
    """mean(alpha * log pi(a|s) - min_i Q_i(s, a)), a reparameterised, + the BC term of
    `SACConfig.bc_weight` on demo rows; aux: metrics, log pi (B,). `features`: an encoding of
    `obs` made by the caller, read by actor and critic alike (None: each encodes `obs`)."""
    action, log_prob = _policy(state, actor_params, batch["obs"], key, features)
    q = state.critic.apply({"params": state.critic_params}, batch["obs"], action, features)
    q = jnp.min(q, axis=0)
    alpha = state.alpha
    mask = batch.get("mask")
    loss = _masked_mean(alpha * log_prob - q, mask)
    metrics = {"train/entropy": -_masked_mean(log_prob, mask)}
    if state.config.bc_weight > 0 and "demo" in batch:
        scale = jax.lax.stop_gradient(_masked_mean(jnp.abs(q), mask))
        bc = _masked_mean(jnp.sum((action - batch["action"]) ** 2, axis=-1), batch["demo"])
        loss = loss + state.config.bc_weight * scale * bc
        metrics["train/bc_loss"] = bc
    metrics["train/actor_loss"] = loss
    return loss, (metrics, log_prob)


def temperature_loss(
    log_alpha: jax.Array,
    log_prob: jax.Array,
    target_entropy: jax.Array,
    mask: jax.Array | None = None,
) -> tuple[jax.Array, Metrics]:
    """-mean(log_alpha * sg(log pi + target_entropy)).

    Written on log(alpha), not alpha: the gradient -(log pi + H) is then independent of alpha's
    scale, so Adam moves log(alpha) at a steady rate (CleanRL's form). Alpha rises when the
    policy's entropy -log pi is below the target, and falls when above.
    """
    gap = jax.lax.stop_gradient(log_prob + target_entropy)
    loss = -_masked_mean(log_alpha * gap, mask)
    return loss, {"train/alpha_loss": loss, "train/alpha": jnp.exp(log_alpha)}


def _adam_step(
    tx: optax.GradientTransformation, params: Any, opt_state: optax.OptState, grads: Any
) -> tuple[Any, optax.OptState]:
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def _critic_update(state: SACState, grads: Any) -> SACState:
    """The critic's Adam step, and the actor's copy of its encoder refreshed (`share_encoder`)."""
    critic_tx = make_optimizers(state.config)[1]
    params, opt_state = _adam_step(critic_tx, state.critic_params, state.critic_opt_state, grads)
    state = state.replace(critic_params=params, critic_opt_state=opt_state)
    if state.config.share_encoder:
        state = state.replace(
            actor_params=_with_critic_encoder(state.actor_params, state.critic_params)
        )
    return state


def _actor_temperature_target(
    state: SACState,
    batch: Batch,
    key: jax.Array,
    metrics: Metrics,
    features: jax.Array | None = None,
) -> tuple[SACState, Metrics]:
    """The actor step (on the updated critic), the temperature step (on its log pi) and the
    target critic's Polyak step; `features`: `obs` encoded by the caller (None: encode)."""
    cfg = state.config
    actor_tx, _, alpha_tx = make_optimizers(cfg)
    grads, (actor_metrics, log_prob) = jax.grad(actor_loss, has_aux=True)(
        state.actor_params, state, batch, key, features
    )
    params, opt_state = _adam_step(actor_tx, state.actor_params, state.actor_opt_state, grads)
    state = state.replace(actor_params=params, actor_opt_state=opt_state)
    metrics = {**metrics, **actor_metrics}

    grad, alpha_metrics = jax.grad(temperature_loss, has_aux=True)(
        state.log_alpha, log_prob, state.target_entropy, batch.get("mask")
    )
    if cfg.autotune_alpha:
        log_alpha, opt_state = _adam_step(alpha_tx, state.log_alpha, state.alpha_opt_state, grad)
        state = state.replace(log_alpha=log_alpha, alpha_opt_state=opt_state)
    metrics.update(alpha_metrics)
    metrics["train/alpha"] = state.alpha

    target = optax.incremental_update(
        state.critic_params, state.target_critic_params, step_size=cfg.tau
    )
    return state.replace(target_critic_params=target, step=state.step + 1), metrics


def gradient_step(state: SACState, batch: Batch, key: jax.Array) -> tuple[SACState, Metrics]:
    """One SAC gradient step on a (B, ...) batch: critic, actor, temperature, target.

    The actor step sees the updated critic; the temperature step uses the log pi of the actor
    step's sample (drawn with the second half of `key`).
    """
    critic_key, actor_key = jax.random.split(key)
    grads, metrics = jax.grad(critic_loss, has_aux=True)(
        state.critic_params, state, batch, critic_key
    )
    state = _critic_update(state, grads)
    return _actor_temperature_target(state, batch, actor_key, metrics)


def encode(state: SACState, critic_params: Any, obs: Mapping[str, jax.Array]) -> jax.Array:
    """The critic's encoder (params `critic_params["encoder"]`) on `obs`: (B, F) features."""
    return state.critic.apply({"params": critic_params}, obs, method=lambda m, o: m.encoder(o))


AuxLoss = Callable[[Any, jax.Array], tuple[jax.Array, Metrics]]
"""`(aux_params, features of obs) -> (loss, metrics)`: a loss added to the critic's, whose
gradient reaches the encoder through the same features (e.g. CURL's InfoNCE)."""


def encode_once_step(
    state: SACState,
    batch: Batch,
    key: jax.Array,
    aux_params: Any = None,
    aux_loss: AuxLoss | None = None,
) -> tuple[SACState, Any, Metrics]:
    """One SAC step that runs the critic's encoder once per observation batch (DrQ-v2's order).

    `f = enc(obs)` carries the critic loss's gradient (and `aux_loss`'s, summed) into the
    encoder; `f' = sg(enc(next_obs))`, from the same pre-step encoder, feeds both the actor's
    next action and the target heads (the target critic's own encoder copy is not read); the
    actor step reads `sg(f)` on the updated heads. `gradient_step` instead re-encodes `obs` after
    the critic step and `next_obs` with the actor's and the target's encoders: 2 more forward
    passes. Needs `share_encoder` (the critic owns the encoder the actor copies).

    Returns the new state, the gradient of the summed loss with respect to `aux_params`, and the
    metrics (the critic's loss without the aux loss, which reports its own).
    """
    if not state.config.share_encoder or "encoder" not in state.critic_params:
        raise ValueError(
            "encode_once_step needs a critic that owns an encoder with params, shared with the "
            "actor (SACConfig.share_encoder)"
        )
    critic_key, actor_key = jax.random.split(key)
    next_features = jax.lax.stop_gradient(encode(state, state.critic_params, batch["next_obs"]))

    def loss(critic_params: Any, aux_params: Any) -> tuple[jax.Array, tuple[Metrics, jax.Array]]:
        features = encode(state, critic_params, batch["obs"])
        value, metrics = critic_loss(
            critic_params, state, batch, critic_key, features, next_features
        )
        if aux_loss is not None:
            extra, extra_metrics = aux_loss(aux_params, features)
            value, metrics = value + extra, {**metrics, **extra_metrics}
        return value, (metrics, features)

    (grads, aux_grads), (metrics, features) = jax.grad(loss, argnums=(0, 1), has_aux=True)(
        state.critic_params, aux_params
    )
    state = _critic_update(state, grads)
    features = jax.lax.stop_gradient(features)
    state, metrics = _actor_temperature_target(state, batch, actor_key, metrics, features)
    return state, aux_grads, metrics


def update(
    state: SACState,
    batch: Batch,
    key: jax.Array,
    step: Callable[[SACState, Batch, jax.Array], tuple[SACState, Metrics]] = gradient_step,
) -> tuple[SACState, Metrics]:
    """G gradient steps, one per slice of the leading axis of `batch` (G, B, ...), by `lax.scan`.

    `step` is one gradient step on a (B, ...) batch: `gradient_step`, or one that augments the
    batch first (`curl.shift_step`). Returns the new state and the metrics averaged over the G
    steps.
    """
    num_steps = jax.tree.leaves(batch)[0].shape[0]
    keys = jax.random.split(key, num_steps)

    def body(carry: SACState, xs: tuple[Batch, jax.Array]) -> tuple[SACState, Metrics]:
        return step(carry, *xs)

    state, metrics = jax.lax.scan(body, state, (batch, keys))
    return state, jax.tree.map(jnp.mean, metrics)


def select_action(
    state: SACState, obs: Mapping[str, jax.Array], key: jax.Array, deterministic: bool = False
) -> jax.Array:
    """Actions (B, A) in [-1, 1]: a sample of the squashed Gaussian, or tanh(mean).

    The actor acts in float32 (`networks.in_float32`) whatever its encoder's `compute_dtype`:
    bf16 speeds the learner's updates, and one float32 policy is what training collects with,
    what is evaluated and what `train.py export` writes. `deterministic` is a Python bool
    (static under `jax.jit`).
    """
    actor = networks.in_float32(state.actor)
    mean, log_std = actor.apply({"params": state.actor_params}, obs)
    if deterministic:
        return networks.deterministic_action(mean)
    action, _ = networks.sample_tanh_gaussian(key, mean, log_std)
    return action


def make_policy(
    state: SACState, obs_keys: tuple[str, ...], deterministic: bool = True
) -> Callable[[Mapping[str, jax.Array], jax.Array], tuple[jax.Array, dict[str, Any]]]:
    """The actor as a policy of Brax's signature `(obs, key) -> (action, extras)` (what
    `evaluation.make_evaluate` takes): it reads the `obs_keys` entries of `obs`, no extras."""

    def policy(obs: Mapping[str, jax.Array], key: jax.Array) -> tuple[jax.Array, dict[str, Any]]:
        action = select_action(state, {k: obs[k] for k in obs_keys}, key, deterministic)
        return action, {}

    return policy
