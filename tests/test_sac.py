"""SAC losses against a NumPy re-implementation, target update, scan/compile and a toy fit."""

from __future__ import annotations

import dataclasses

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_reach import networks, sac

B, A, G = 8, 6, 4
HIDDEN = (32, 32)
CFG = sac.SACConfig(
    batch_size=B,
    updates_per_step=G,
    actor_hidden=HIDDEN,
    critic_hidden=HIDDEN,
    critic_layer_norm=False,
    gamma=0.9,
    init_alpha=0.3,
    critic_lr=3e-3,
    actor_lr=1e-3,
)


# Jitted once per module: op-by-op dispatch on a small CPU would spend the suite compiling.
_init = jax.jit(sac.init, static_argnums=(2, 3))
_critic_loss = jax.jit(sac.critic_loss)
_actor_loss = jax.jit(sac.actor_loss)
_soft_target = jax.jit(sac.soft_target)
_gradient_step = jax.jit(sac.gradient_step)
_update = jax.jit(sac.update)


def _obs(key: jax.Array, lead: tuple[int, ...]) -> dict[str, jax.Array]:
    k1, k2, k3 = jax.random.split(key, 3)
    return {
        "joints": jax.random.normal(k1, lead + (6,)),
        "tip": jax.random.uniform(k3, lead + (3,)),
        "target": jax.random.uniform(k2, lead + (3,)),
    }


def _batch(key: jax.Array, lead: tuple[int, ...] = (B,)) -> dict:
    keys = jax.random.split(key, 5)
    return {
        "obs": _obs(keys[0], lead),
        "action": jax.random.uniform(keys[1], lead + (A,), minval=-1.0, maxval=1.0),
        "reward": jax.random.normal(keys[2], lead),
        "terminal": (jax.random.uniform(keys[3], lead) < 0.3).astype(jnp.float32),
        "next_obs": _obs(keys[4], lead),
    }


@jax.jit
def _perturb(params, key: jax.Array, scale: float = 0.3):
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    noisy = [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    return jax.tree.unflatten(tree, noisy)


@pytest.fixture(scope="module")
def state() -> sac.SACState:
    """Init, then perturb params so the small-init heads give non-trivial outputs and the target
    differs from the online critic."""
    s = _init(jax.random.key(0), _obs(jax.random.key(1), (B,)), A, CFG)
    return s.replace(
        actor_params=_perturb(s.actor_params, jax.random.key(2)),
        critic_params=_perturb(s.critic_params, jax.random.key(3)),
        target_critic_params=_perturb(s.target_critic_params, jax.random.key(4)),
    )


@pytest.fixture(scope="module")
def batch() -> dict:
    return _batch(jax.random.key(5))


# ---- NumPy reference -----------------------------------------------------------------------------


def _np(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def _np_mlp(p: dict, x: np.ndarray) -> np.ndarray:
    for i in range(len(HIDDEN)):
        layer = p[f"Dense_{i}"]
        x = np.maximum(x @ layer["kernel"] + layer["bias"], 0.0)  # relu after every layer
    return x


def _np_features(obs: dict) -> np.ndarray:
    return np.concatenate([np.asarray(obs[k]) for k in ("joints", "tip", "target")], axis=-1)


def _np_actor(p: dict, obs: dict) -> tuple[np.ndarray, np.ndarray]:
    h = _np_mlp(p["MLP_0"], _np_features(obs))
    mean = h @ p["mean"]["kernel"] + p["mean"]["bias"]
    raw = h @ p["log_std"]["kernel"] + p["log_std"]["bias"]
    lo, hi = CFG.log_std_min, CFG.log_std_max
    return mean, lo + 0.5 * (hi - lo) * (np.tanh(raw) + 1.0)


def _np_critic(p: dict, obs: dict, action: np.ndarray) -> np.ndarray:
    x = np.concatenate([_np_features(obs), np.asarray(action)], axis=-1)
    qs = []
    for i in range(CFG.num_qs):
        head = jax.tree.map(lambda leaf, i=i: leaf[i], p["qs"])
        h = _np_mlp(head["MLP_0"], x)
        qs.append((h @ head["Dense_0"]["kernel"] + head["Dense_0"]["bias"])[:, 0])
    return np.stack(qs)  # (num_qs, B)


def _np_sample(p: dict, obs: dict, key: jax.Array) -> tuple[np.ndarray, np.ndarray]:
    mean, log_std = _np_actor(p, obs)
    eps = np.asarray(jax.random.normal(key, mean.shape), np.float64)
    u = mean + np.exp(log_std) * eps
    gauss = np.sum(-0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)
    # log(1 - tanh(u)^2) = -2 log cosh(u), with log cosh(u) = |u| + log1p(exp(-2|u|)) - log 2.
    log_cosh = np.abs(u) + np.log1p(np.exp(-2.0 * np.abs(u))) - np.log(2.0)
    return np.tanh(u), gauss + np.sum(2.0 * log_cosh, axis=-1)


def _np_target(state: sac.SACState, batch: dict, key: jax.Array) -> np.ndarray:
    actor_p, target_p = _np(state.actor_params), _np(state.target_critic_params)
    alpha = float(state.alpha)
    next_a, next_logp = _np_sample(actor_p, batch["next_obs"], key)
    next_q = _np_critic(target_p, batch["next_obs"], next_a).min(axis=0)
    term = np.asarray(batch["terminal"])
    return np.asarray(batch["reward"]) + CFG.gamma * (1.0 - term) * (next_q - alpha * next_logp)


def test_target_without_entropy_backup(state, batch):
    # backup_entropy=False: y = r + gamma (1 - terminal) min Q'(s', a'), no -alpha log pi term.
    key = jax.random.key(17)
    plain = state.replace(config=dataclasses.replace(state.config, backup_entropy=False))
    actor_p, target_p = _np(state.actor_params), _np(state.target_critic_params)
    next_a, _ = _np_sample(actor_p, batch["next_obs"], key)
    next_q = _np_critic(target_p, batch["next_obs"], next_a).min(axis=0)
    term = np.asarray(batch["terminal"])
    expected = np.asarray(batch["reward"]) + CFG.gamma * (1.0 - term) * next_q
    got = np.asarray(sac.soft_target(plain, batch, key))
    np.testing.assert_allclose(got, expected, rtol=2e-5, atol=1e-5)


# ---- losses --------------------------------------------------------------------------------------


def test_critic_loss_matches_numpy(state, batch):
    key = jax.random.key(10)
    loss, metrics = _critic_loss(state.critic_params, state, batch, key)
    y = _np_target(state, batch, key)
    q = _np_critic(_np(state.critic_params), batch["obs"], batch["action"])
    expected = sum(np.mean((q_i - y) ** 2) for q_i in q)
    np.testing.assert_allclose(float(loss), expected, rtol=2e-5)
    np.testing.assert_allclose(float(metrics["train/q_mean"]), q.mean(), rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(float(metrics["train/target_q_mean"]), y.mean(), rtol=2e-5)


def test_actor_loss_matches_numpy(state, batch):
    key = jax.random.key(11)
    loss, (metrics, log_prob) = _actor_loss(state.actor_params, state, batch, key)
    a, logp = _np_sample(_np(state.actor_params), batch["obs"], key)
    q = _np_critic(_np(state.critic_params), batch["obs"], a).min(axis=0)
    alpha = float(state.alpha)
    np.testing.assert_allclose(float(loss), np.mean(alpha * logp - q), rtol=2e-5)
    np.testing.assert_allclose(np.asarray(log_prob), logp, rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(float(metrics["train/entropy"]), -logp.mean(), rtol=2e-5)


def test_actor_loss_behaviour_cloning_term(state, batch):
    """bc_weight > 0 adds bc_weight * mean|min Q| * mean over the demo rows of ||a - a_demo||^2."""
    key = jax.random.key(11)
    demo = (np.arange(B) < B // 2).astype(np.float32)
    bc_state = state.replace(config=dataclasses.replace(state.config, bc_weight=0.4))
    loss, (metrics, _) = _actor_loss(
        bc_state.actor_params, bc_state, {**batch, "demo": jnp.asarray(demo)}, key
    )
    a, logp = _np_sample(_np(state.actor_params), batch["obs"], key)
    q = _np_critic(_np(state.critic_params), batch["obs"], a).min(axis=0)
    bc = np.sum((a - np.asarray(batch["action"])) ** 2, axis=-1)[demo > 0].mean()
    expected = np.mean(float(state.alpha) * logp - q) + 0.4 * np.abs(q).mean() * bc
    np.testing.assert_allclose(float(loss), expected, rtol=2e-5)
    np.testing.assert_allclose(float(metrics["train/bc_loss"]), bc, rtol=2e-5)


def test_tanh_log_prob_is_finite_when_saturated():
    mean = jnp.full((2, A), 30.0)
    action, log_prob = networks.sample_tanh_gaussian(
        jax.random.key(0), mean, jnp.full((2, A), -5.0)
    )
    assert bool(jnp.all(jnp.isfinite(log_prob)))
    assert bool(jnp.all(jnp.abs(action) <= 1.0))


def test_temperature_loss_value_gradient_and_direction(state, batch):
    log_prob = jnp.linspace(-8.0, 2.0, B)
    log_alpha = jnp.asarray(np.log(0.3), jnp.float32)
    target_entropy = jnp.asarray(-float(A))
    loss, metrics = sac.temperature_loss(log_alpha, log_prob, target_entropy)
    gap = np.asarray(log_prob) + (-A)
    np.testing.assert_allclose(float(loss), -np.log(0.3) * gap.mean(), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["train/alpha"]), 0.3, rtol=1e-6)
    grad = jax.grad(lambda la: sac.temperature_loss(la, log_prob, target_entropy)[0])(log_alpha)
    np.testing.assert_allclose(float(grad), -gap.mean(), rtol=1e-5)
    # Entropy -log pi below the target (log pi + H > 0): a descent step raises alpha.
    low_entropy = jnp.full((B,), 10.0)
    g = jax.grad(lambda la: sac.temperature_loss(la, low_entropy, target_entropy)[0])(log_alpha)
    assert float(g) < 0.0

    # In a full gradient step, log_alpha takes Adam's first step on that gradient, -lr * sign.
    new_state, _ = _gradient_step(state, batch, jax.random.key(12))
    _, actor_key = jax.random.split(jax.random.key(12))
    _, logp = _np_sample(_np(state.actor_params), batch["obs"], actor_key)
    g = -(logp.mean() + float(state.target_entropy))
    expected = float(state.log_alpha) - CFG.alpha_lr * np.sign(g)
    np.testing.assert_allclose(float(new_state.log_alpha), expected, rtol=0, atol=1e-7)


def test_fixed_alpha_stays(state, batch):
    fixed = state.replace(config=dataclasses.replace(CFG, autotune_alpha=False))
    s2, metrics = _gradient_step(fixed, batch, jax.random.key(1))
    np.testing.assert_allclose(float(s2.alpha), CFG.init_alpha, rtol=1e-6)
    np.testing.assert_allclose(float(metrics["train/alpha"]), CFG.init_alpha, rtol=1e-6)


def test_terminal_stops_bootstrap_but_timeout_does_not(state, batch):
    key = jax.random.key(13)
    reward = np.asarray(batch["reward"])
    ended = {**batch, "terminal": jnp.ones((B,))}
    # A timeout is stored with terminal = 0: the target bootstraps through the final state.
    timeout = {**batch, "terminal": jnp.zeros((B,))}
    np.testing.assert_allclose(np.asarray(_soft_target(state, ended, key)), reward, rtol=1e-6)
    y = np.asarray(_soft_target(state, timeout, key))
    np.testing.assert_allclose(y, _np_target(state, timeout, key), rtol=2e-5, atol=1e-5)
    assert np.all(np.abs(y - reward) > 1e-3)


def test_an_n_step_discount_takes_gammas_place(state, batch):
    key = jax.random.key(14)
    discount = jnp.linspace(0.5, 0.9, B)
    y = np.asarray(_soft_target(state, {**batch, "discount": discount}, key))
    one_step = _np_target(state, batch, key) - np.asarray(batch["reward"])  # gamma * soft V
    expected = np.asarray(batch["reward"]) + np.asarray(discount) / CFG.gamma * one_step
    np.testing.assert_allclose(y, expected, rtol=2e-5, atol=1e-5)


def test_mask_drops_samples(state, batch):
    key = jax.random.key(14)
    mask = jnp.array([1.0] * (B // 2) + [0.0] * (B // 2))
    masked = {**batch, "mask": mask}
    half = jax.tree.map(lambda x: x[: B // 2], batch)
    full_loss, _ = _critic_loss(state.critic_params, state, masked, key)
    y = _np_target(state, batch, key)[: B // 2]
    q = _np_critic(_np(state.critic_params), half["obs"], half["action"])
    np.testing.assert_allclose(float(full_loss), sum(np.mean((q_i - y) ** 2) for q_i in q), 2e-5)


# ---- update --------------------------------------------------------------------------------------


def test_target_moves_by_exactly_tau(state, batch):
    new_state, _ = _gradient_step(state, batch, jax.random.key(15))
    expected = jax.tree.map(
        lambda new, old: CFG.tau * new + (1.0 - CFG.tau) * old,
        new_state.critic_params,
        state.target_critic_params,
    )
    chex.assert_trees_all_close(new_state.target_critic_params, expected, rtol=1e-6, atol=1e-7)
    moved = jax.tree.map(
        lambda a, b: float(jnp.abs(a - b).max()),
        new_state.target_critic_params,
        state.target_critic_params,
    )
    assert max(jax.tree.leaves(moved)) > 0.0


def test_update_scans_and_compiles_once(state, monkeypatch):
    traces = {"update": 0, "critic_loss": 0}
    original = sac.critic_loss

    def counting_critic_loss(*args):
        traces["critic_loss"] += 1
        return original(*args)

    monkeypatch.setattr(sac, "critic_loss", counting_critic_loss)

    def counted(s, b, k):
        traces["update"] += 1
        return sac.update(s, b, k)

    step = jax.jit(counted)
    s = state
    for i in range(3):
        s, metrics = step(s, _batch(jax.random.key(20 + i), (G, B)), jax.random.key(30 + i))
    assert traces == {"update": 1, "critic_loss": 1}  # G steps, one trace of the loss: a scan
    assert int(s.step) == 3 * G
    for name in ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean"):
        assert f"train/{name}" in metrics
        assert metrics[f"train/{name}"].shape == ()
    chex.assert_tree_all_finite((s, metrics))
    # A state from a separate `init` (e.g. restored from a checkpoint) reuses the compiled step.
    fresh = _init(jax.random.key(99), _obs(jax.random.key(1), (B,)), A, CFG)
    assert jax.tree.structure(fresh) == jax.tree.structure(s)
    step(fresh, _batch(jax.random.key(50), (G, B)), jax.random.key(51))
    assert traces["update"] == 1


def test_a_few_updates_reduce_the_critic_loss():
    data = _batch(jax.random.key(40))
    data["reward"] = 2.0 + data["obs"]["joints"][:, 0]  # learnable from the observation
    s = _init(jax.random.key(41), data["obs"], A, CFG)
    repeated = jax.tree.map(lambda x: jnp.broadcast_to(x, (G,) + x.shape), data)
    first, _ = _critic_loss(s.critic_params, s, data, jax.random.key(0))
    for i in range(50):
        s, metrics = _update(s, repeated, jax.random.key(100 + i))
    last, _ = _critic_loss(s.critic_params, s, data, jax.random.key(0))
    assert all(bool(jnp.isfinite(x)) for x in metrics.values())
    assert float(last) < 0.2 * float(first), (float(first), float(last))


# ---- actions and encoders ------------------------------------------------------------------------


def test_select_action(state, batch):
    obs = batch["obs"]
    sampled = sac.select_action(state, obs, jax.random.key(0))
    mode = jax.jit(sac.select_action, static_argnames="deterministic")(
        state, obs, jax.random.key(1), deterministic=True
    )
    mean, _ = _np_actor(_np(state.actor_params), obs)
    np.testing.assert_allclose(np.asarray(mode), np.tanh(mean), rtol=1e-5, atol=1e-6)
    assert sampled.shape == (B, A)
    assert bool(jnp.all(jnp.abs(sampled) <= 1.0))


def test_flatten_state_obs():
    obs = _obs(jax.random.key(0), (B,))
    flat = networks.flatten_state_obs(obs)
    assert flat.shape == (B, 12)
    np.testing.assert_array_equal(np.asarray(flat[:, 6:9]), np.asarray(obs["tip"]))
    np.testing.assert_array_equal(np.asarray(flat[:, 9:]), np.asarray(obs["target"]))


class _DenseEncoder(nn.Module):
    @nn.compact
    def __call__(self, obs):
        return nn.tanh(nn.Dense(5)(networks.flatten_state_obs(obs)))


def test_shared_encoder_is_the_critics(batch):
    cfg = sac.SACConfig(batch_size=B, actor_hidden=(16,), critic_hidden=(16,), share_encoder=True)
    s = jax.jit(lambda k, o: sac.init(k, o, A, cfg, encoder=_DenseEncoder()))(
        jax.random.key(0), batch["obs"]
    )
    assert "encoder" in s.actor_params and "encoder" in s.critic_params
    s2, _ = _gradient_step(s, batch, jax.random.key(1))
    chex.assert_trees_all_equal(s2.actor_params["encoder"], s2.critic_params["encoder"])
    changed = jax.tree.map(
        lambda a, b: float(jnp.abs(a - b).max()),
        s2.critic_params["encoder"],
        s.critic_params["encoder"],
    )
    assert max(jax.tree.leaves(changed)) > 0.0  # the critic loss trains it


def test_paper_preset():
    cfg = sac.SACConfig.paper()
    assert (cfg.gamma, cfg.tau, cfg.actor_lr, cfg.critic_lr, cfg.alpha_lr) == (
        0.95,
        0.005,
        5e-3,
        5e-3,
        1e-4,
    )
    assert (cfg.init_alpha, cfg.buffer_size, cfg.batch_size) == (0.2, 100_000, 32)
    assert hash(cfg) == hash(sac.SACConfig.paper())
