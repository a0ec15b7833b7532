"""CURL and the image pipeline: InfoNCE vs NumPy, crops, momentum update, the actor's stop-gradient,
and tiny curl / image training runs (one trace, finite losses, checkpoint restore + evaluation).

The pure parts run on synthetic 16x16 frames. The training runs compile a whole epoch (MJX step,
both cameras, SAC + CURL updates) once per trainer, shared by the tests through module fixtures.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from collections.abc import Callable
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jit_count import CountingJit

from mjx_reach import checkpoint, curl, evaluation, networks, sac, training
from mjx_reach.env import EnvConfig
from mjx_reach.pipelines import get_pipeline

# About halves the CPU compiles; every comparison is between runs of the same compiled functions.
FAST_COMPILE = {"xla_backend_optimization_level": 0}

SIZE = 16  # frame side of every test here
B = 8
# CURL's own two steps in float32, the numerics the tests below check exactly; the default's
# joint step and bf16 encoders are replaced in where a test is about them.
CURL_CONFIG = curl.CurlConfig(
    num_filters=8, latent_dim=16, update="separate", compute_dtype="float32"
)
SAC_CONFIG = sac.SACConfig(
    batch_size=B,
    updates_per_step=2,
    actor_hidden=(16,),
    critic_hidden=(16,),
    buffer_size=400,
    min_replay_size=4,
)
ENV_CONFIG = EnvConfig(image_size=SIZE, episode_length=8)
CURL_TRAINER = training.Trainer(
    training.TrainConfig(pipeline="curl", num_envs=2, steps_per_epoch=5),
    ENV_CONFIG,
    SAC_CONFIG,
    CURL_CONFIG,
)
IMAGE_TRAINER = dataclasses.replace(
    CURL_TRAINER, config=dataclasses.replace(CURL_TRAINER.config, pipeline="image")
)
SAC_LOSS_KEYS = ("train/critic_loss", "train/actor_loss", "train/alpha_loss")
CURL_KEYS = ("train/curl_loss", "train/curl_accuracy")


def _jit(fn: Callable, **kwargs: Any) -> Callable:
    return jax.jit(fn, compiler_options=FAST_COMPILE, **kwargs)


# Jitted once for the module: op-by-op dispatch would spend the suite compiling.
_crop = _jit(curl.random_crop, static_argnums=(2, 3))
_contrastive_step = _jit(curl.contrastive_step)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _frames(key: jax.Array, n: int = B, size: int = SIZE) -> jax.Array:
    """(n, 2, size, size, 3) uint8 random camera frames."""
    return jax.random.randint(key, (n, 2, size, size, 3), 0, 256).astype(jnp.uint8)


def _leaves(tree: Any) -> list[np.ndarray]:
    """Host copies of the leaves; typed PRNG keys as their raw key data."""
    return [
        np.asarray(
            jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x
        )
        for x in jax.tree.leaves(tree)
    ]


def _trees_equal(a: Any, b: Any) -> bool:
    la, lb = _leaves(a), _leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


# --- InfoNCE -------------------------------------------------------------------------------------


def _numpy_info_nce(q: np.ndarray, k: np.ndarray, w: np.ndarray, mask: np.ndarray | None):
    q, k, w = (np.asarray(x, np.float64) for x in (q, k, w))
    logits = np.einsum("iz,zy,jy->ij", q, w, k)
    logits = logits - logits.max(axis=1, keepdims=True)
    log_softmax = logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))
    per_row = -np.diag(log_softmax)
    mask = np.ones(len(q)) if mask is None else np.asarray(mask, np.float64)
    return logits, (per_row * mask).sum() / mask.sum()


def test_info_nce_logits_and_loss_match_numpy():
    kq, kk, kw, km = jax.random.split(jax.random.key(0), 4)
    q = jax.random.normal(kq, (6, 5))
    k = jax.random.normal(kk, (6, 5))
    w = jax.random.uniform(kw, (5, 5))
    mask = (jax.random.uniform(km, (6,)) < 0.7).astype(jnp.float32).at[0].set(1.0)
    logits = _jit(curl.info_nce_logits)(q, k, w)
    ref_logits, ref_loss = _numpy_info_nce(q, k, w, None)
    np.testing.assert_allclose(logits, ref_logits, rtol=1e-5, atol=1e-5)
    assert np.allclose(np.max(np.asarray(logits), axis=1), 0.0)
    np.testing.assert_allclose(curl.info_nce_loss(logits), ref_loss, rtol=1e-5)
    _, ref_masked = _numpy_info_nce(q, k, w, mask)
    np.testing.assert_allclose(curl.info_nce_loss(logits, mask), ref_masked, rtol=1e-5)
    # Positives on the diagonal far above the rest: the loss goes to 0.
    assert float(curl.info_nce_loss(100.0 * jnp.eye(6))) < 1e-6


# --- augmentation --------------------------------------------------------------------------------


def test_stack_cameras_puts_front_then_wrist_channels():
    frames = _frames(jax.random.key(1), n=2)
    stacked = networks.stack_cameras(frames)
    assert stacked.shape == (2, SIZE, SIZE, 6) and stacked.dtype == jnp.uint8
    np.testing.assert_array_equal(stacked[..., :3], frames[:, 0])
    np.testing.assert_array_equal(stacked[..., 3:], frames[:, 1])


def _find_offset(crop: np.ndarray, padded: np.ndarray, size: int) -> tuple[int, int]:
    """The (top, left) at which `crop` (2, S, S, 3) sits in `padded` (2, H', W', 3)."""
    hits = [
        (t, l)
        for t in range(padded.shape[1] - size + 1)
        for l in range(padded.shape[2] - size + 1)  # noqa: E741
        if np.array_equal(padded[:, t : t + size, l : l + size], crop)
    ]
    assert hits, "the crop is no window of the padded frame"
    return hits[0]


def test_random_crop_keeps_shape_varies_with_key_and_is_a_window():
    frames = _frames(jax.random.key(2))
    crop = _crop
    a = crop(jax.random.key(3), frames, None, 4)
    b = crop(jax.random.key(4), frames, None, 4)
    assert a.shape == frames.shape and a.dtype == jnp.uint8
    np.testing.assert_array_equal(a, crop(jax.random.key(3), frames, None, 4))
    assert not np.array_equal(a, b)
    padded = np.pad(np.asarray(frames), [(0, 0), (0, 0), (4, 4), (4, 4), (0, 0)], mode="edge")
    offsets = {_find_offset(np.asarray(a[i]), padded[i], SIZE) for i in range(B)}
    # One key per frame: the frames of one batch are not all shifted alike.
    assert len(offsets) > 1 and all(0 <= t <= 8 and 0 <= l <= 8 for t, l in offsets)  # noqa: E741
    smaller = crop(jax.random.key(5), frames, 12, 0)
    assert smaller.shape == (B, 2, 12, 12, 3)


def test_center_crop_is_deterministic_and_matches_the_acting_path():
    frames = _frames(jax.random.key(6))
    # Pad and crop back: the centre crop is the frame itself.
    np.testing.assert_array_equal(curl.center_crop(frames, None, 4), frames)
    np.testing.assert_array_equal(curl.center_crop(frames, SIZE, 4), frames)
    # A smaller crop: the middle window, with or without padding, as the encoder cuts it.
    expected = np.asarray(frames)[:, :, 2:14, 2:14]
    for pad in (0, 4):
        np.testing.assert_array_equal(curl.center_crop(frames, 12, pad), expected)
    stacked = networks.stack_cameras(frames)
    np.testing.assert_array_equal(
        networks.center_crop(stacked, 12), networks.stack_cameras(jnp.asarray(expected))
    )


def test_encoder_centre_crops_whole_frames_to_the_training_crop():
    """Acting on whole frames = acting on their centre crop (what training is centred on)."""
    frames = _frames(jax.random.key(7), n=3)
    encoder = curl.make_pixel_encoder(dataclasses.replace(CURL_CONFIG, pad=0, crop_size=12))
    params = _jit(encoder.init)(jax.random.key(8), frames[:, :, :12, :12])
    apply = _jit(encoder.apply)
    whole = apply(params, frames)
    cropped = apply(params, curl.center_crop(frames, 12, 0))
    np.testing.assert_allclose(whole, cropped, rtol=1e-6)
    assert whole.shape == (3, CURL_CONFIG.latent_dim)


def test_colour_jitter_shifts_each_views_channels_and_keeps_the_crops():
    frames = jax.random.randint(jax.random.key(50), (B, 2, SIZE, SIZE, 3), 60, 190)
    frames = frames.astype(jnp.uint8)  # 0.2 of the range is 51 levels: nothing clips
    batch = {"obs": {"pixels": frames}, "next_obs": {"pixels": 255 - frames}}
    jitter = dataclasses.replace(CURL_CONFIG, colour_jitter=0.2)
    augment = _jit(curl.augment, static_argnums=2)
    key = jax.random.key(51)
    plain, plain_key = augment(key, batch, CURL_CONFIG)
    views, key_view = augment(key, batch, jitter)
    for shifted, base in (
        (views["obs"]["pixels"], plain["obs"]["pixels"]),
        (views["next_obs"]["pixels"], plain["next_obs"]["pixels"]),
        (key_view, plain_key),
    ):
        assert shifted.dtype == jnp.uint8
        gap = np.asarray(shifted, np.int32) - np.asarray(base, np.int32)
        # One offset per frame and channel, over both cameras and every pixel: the same crops.
        per_frame = gap[:, :1, :1, :1, :]
        np.testing.assert_array_equal(gap, np.broadcast_to(per_frame, gap.shape))
        assert np.abs(per_frame).max() <= 51 and len(np.unique(per_frame[:, 0, 0, 0, 0])) > 1
    # The views' offsets are their own.
    assert not np.array_equal(views["obs"]["pixels"] - plain["obs"]["pixels"], key_view - plain_key)
    with pytest.raises(ValueError, match="colour-jitter"):
        curl.CurlConfig(colour_jitter=1.5)


def test_crop_and_encoder_sizes_are_checked():
    with pytest.raises(ValueError, match="crop_size"):
        dataclasses.replace(CURL_CONFIG, crop_size=20).check_frames(SIZE)
    with pytest.raises(ValueError, match="too small"):
        dataclasses.replace(CURL_CONFIG, encoder="curl").check_frames(8)
    dataclasses.replace(CURL_CONFIG, encoder="curl").check_frames(SIZE)
    with pytest.raises(ValueError, match="encoder"):
        curl.CurlConfig(encoder="resnet")
    with pytest.raises(ValueError, match="does not fit"):
        curl.random_crop(jax.random.key(0), _frames(jax.random.key(1)), 20, 1)


# --- momentum encoder ----------------------------------------------------------------------------


def test_ema_update_moves_the_key_encoder_by_exactly_tau():
    k1, k2 = jax.random.split(jax.random.key(9))
    online = {"a": jax.random.normal(k1, (4, 3)), "b": {"c": jnp.arange(5.0)}}
    target = {"a": jax.random.normal(k2, (4, 3)), "b": {"c": jnp.zeros(5)}}
    new = curl.ema_update(online, target, 0.05)
    moved = jax.tree.map(lambda n, t: n - t, new, target)
    step = jax.tree.map(lambda o, t: 0.05 * (o - t), online, target)
    chex.assert_trees_all_close(moved, step, rtol=1e-6, atol=1e-7)


# --- SAC + CURL on a synthetic batch -------------------------------------------------------------


def _obs(key: jax.Array, lead: tuple[int, ...] = (B,)) -> dict[str, jax.Array]:
    k1, k2 = jax.random.split(key)
    frames = jax.random.randint(k2, lead + (2, SIZE, SIZE, 3), 0, 256).astype(jnp.uint8)
    return {"joints": jax.random.normal(k1, lead + (6,)), "pixels": frames}


def _batch(key: jax.Array, lead: tuple[int, ...] = (B,)) -> dict[str, Any]:
    keys = jax.random.split(key, 4)
    return {
        "obs": _obs(keys[0], lead),
        "action": jax.random.uniform(keys[1], lead + (6,), minval=-1.0, maxval=1.0),
        "reward": jax.random.normal(keys[2], lead),
        "terminal": jnp.zeros(lead),
        "next_obs": _obs(keys[3], lead),
    }


@pytest.fixture(scope="module")
def agent_and_curl() -> tuple[sac.SACState, curl.CurlState]:
    cfg = dataclasses.replace(SAC_CONFIG, share_encoder=True)

    @_jit
    def init(key):
        k1, k2 = jax.random.split(key)
        agent = sac.init(k1, _obs(jax.random.key(0)), 6, cfg, curl.make_encoder(CURL_CONFIG))
        return agent, curl.init(k2, agent, CURL_CONFIG)

    return init(jax.random.key(10))


def test_actor_gradient_does_not_reach_the_encoder(agent_and_curl):
    agent, _ = agent_and_curl
    batch = _batch(jax.random.key(11))
    grads, _ = _jit(jax.grad(sac.actor_loss, has_aux=True))(
        agent.actor_params, agent, batch, jax.random.key(12)
    )
    assert all(np.all(g == 0) for g in _leaves(grads["encoder"]))
    assert any(np.any(g != 0) for g in _leaves({k: v for k, v in grads.items() if k != "encoder"}))
    # The critic loss does train the encoder.
    critic_grads, _ = _jit(jax.grad(sac.critic_loss, has_aux=True))(
        agent.critic_params, agent, batch, jax.random.key(13)
    )
    assert any(np.any(g != 0) for g in _leaves(critic_grads["encoder"]))


def test_curl_step_trains_encoder_and_w_and_keeps_the_actor_copy_in_sync(agent_and_curl):
    agent, state = agent_and_curl
    batch = _batch(jax.random.key(14), (2, B))
    new_agent, new_state, metrics = _jit(curl.update)(agent, state, batch, jax.random.key(15))
    assert int(new_agent.step) == 2 and int(new_state.step) == 2
    assert all(np.isfinite(float(metrics[k])) for k in SAC_LOSS_KEYS + CURL_KEYS)
    encoder = curl.query_params(new_agent)
    assert not _trees_equal(encoder, curl.query_params(agent))
    assert not np.array_equal(new_state.w, state.w)
    # The actor reads the critic's latest encoder (after the contrastive step) and never its own.
    assert _trees_equal(new_agent.actor_params["encoder"], new_agent.critic_params["encoder"])
    assert not _trees_equal(new_state.key_params, state.key_params)


def test_a_curl_step_runs_the_encoder_once_per_params_and_view(agent_and_curl):
    """One curl step's program encodes 7 times forward, as CURL's code does (next obs: actor and
    target critic; obs: the critic loss, then after the critic step the actor loss, its critic
    term and InfoNCE's query; the key view) and 2 times backward (critic loss, InfoNCE: a conv's
    weight gradient per layer, an input gradient for all but the first). The 3 passes after the
    critic step read the same params (the actor's encoder is the critic's, not a copy) and the
    same crop, so XLA computes them once: 5 forward passes run."""
    agent, state = agent_and_curl
    key = jax.random.key(19)
    lowered = _jit(curl.gradient_step).lower(agent, state, _batch(key), key)
    layers = len(CURL_CONFIG.strides)
    backward = 2 * (2 * layers - 1)
    assert lowered.as_text().count("stablehlo.convolution") == 7 * layers + backward
    compiled = lowered.compile().as_text()
    assert len(re.findall(r" convolution\(", compiled)) == 5 * layers + backward


def test_given_features_skip_the_encoders_and_give_the_same_outputs(agent_and_curl):
    agent, _ = agent_and_curl
    batch = _batch(jax.random.key(40))
    obs, action = batch["obs"], batch["action"]

    @_jit
    def outputs(agent: sac.SACState, features: jax.Array | None):
        q = agent.critic.apply({"params": agent.critic_params}, obs, action, features)
        return q, agent.actor.apply({"params": agent.actor_params}, obs, features)

    features = _jit(sac.encode)(agent, agent.critic_params, obs)
    assert features.shape == (B, CURL_CONFIG.latent_dim + 6)
    # The same ops in another jit (fused differently): float32 rounding apart.
    chex.assert_trees_all_close(
        outputs(agent, features), outputs(agent, None), rtol=1e-5, atol=1e-6
    )
    # Features are all they read: frames of another batch change nothing.
    other = {**obs, "pixels": 255 - obs["pixels"]}
    q = _jit(agent.critic.apply)({"params": agent.critic_params}, other, action, features)
    np.testing.assert_array_equal(q, outputs(agent, features)[0])


def test_encode_once_matches_the_critic_step_where_the_encoders_agree(agent_and_curl):
    """On a fresh state the actor's and the target's encoders equal the critic's, so the one
    encoding of `next_obs` is theirs too: `encode_once_step`'s critic step (no aux loss) is
    `gradient_step`'s. Its actor step differs: it reads the features of before the critic step."""
    agent, _ = agent_and_curl
    batch, key = _batch(jax.random.key(41)), jax.random.key(42)
    once, aux_grads, metrics = _jit(sac.encode_once_step)(agent, batch, key)
    assert aux_grads is None
    twice, twice_metrics = _jit(sac.gradient_step)(agent, batch, key)
    chex.assert_trees_all_close(once.critic_params, twice.critic_params, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        metrics["train/critic_loss"], twice_metrics["train/critic_loss"], rtol=1e-6
    )
    assert not _trees_equal(once.actor_params["mean"], agent.actor_params["mean"])
    assert _trees_equal(once.actor_params["encoder"], once.critic_params["encoder"])
    with pytest.raises(ValueError, match="share_encoder"):
        sac.encode_once_step(agent.replace(config=SAC_CONFIG), batch, key)


def test_a_joint_curl_step_encodes_each_view_once_and_trains_both_losses(agent_and_curl):
    """`CurlConfig.update="joint"`: 3 forward passes (obs, next obs, the key view) and 1 backward
    in the program, against the separate update's 7 and 2 (before XLA's CSE)."""
    agent, state = agent_and_curl
    joint = dataclasses.replace(CURL_CONFIG, update="joint")
    state = _jit(functools.partial(curl.init, cfg=joint))(jax.random.key(43), agent)
    assert set(state.opt_state[0].mu) == {"w"}  # the critic's Adam steps the encoder
    batch, key = _batch(jax.random.key(44), (2, B)), jax.random.key(45)
    layers = len(joint.strides)
    one = jax.tree.map(lambda x: x[0], batch)
    lowered = _jit(curl.gradient_step).lower(agent, state, one, key)
    assert lowered.as_text().count("stablehlo.convolution") == 3 * layers + 2 * layers - 1

    new_agent, new_state, metrics = _jit(curl.update)(agent, state, batch, key)
    assert int(new_agent.step) == 2 and int(new_state.step) == 2
    assert all(np.isfinite(float(metrics[k])) for k in SAC_LOSS_KEYS + CURL_KEYS)
    assert not np.array_equal(new_state.w, state.w)
    assert _trees_equal(new_agent.actor_params["encoder"], new_agent.critic_params["encoder"])
    assert not _trees_equal(new_state.key_params, state.key_params)
    # InfoNCE's gradient reaches the encoder, and only the encoder: without it the Q heads end
    # where they do with it (to rounding: another program), the encoder elsewhere.
    crop_key, sac_key = jax.random.split(key)
    views = curl.augment(crop_key, one, joint)[0]
    sac_only, _, _ = _jit(sac.encode_once_step)(agent, views, sac_key)
    with_curl, _, _ = _jit(curl.gradient_step)(agent, state, one, key)
    chex.assert_trees_all_close(
        with_curl.critic_params["qs"], sac_only.critic_params["qs"], rtol=1e-5, atol=1e-7
    )
    gaps = jax.tree.map(
        lambda a, b: float(jnp.max(jnp.abs(a - b))),
        curl.query_params(with_curl),
        curl.query_params(sac_only),
    )
    assert max(jax.tree.leaves(gaps)) > 1e-5  # Adam's first step moves each param by ~lr, 3e-4


def test_the_joint_update_is_refused_with_a_critic_of_the_true_state():
    config = dataclasses.replace(CURL_TRAINER.config, asymmetric_critic=True)
    joint = dataclasses.replace(CURL_CONFIG, update="joint")
    with pytest.raises(ValueError, match="--curl.update separate"):
        dataclasses.replace(CURL_TRAINER, config=config, curl_config=joint)
    with pytest.raises(ValueError, match="'separate' or 'joint'"):
        curl.CurlConfig(update="fused")


# bf16 has 8 significant bits (relative rounding 2**-9); through 2 convs, a dense layer and the
# LayerNorm the losses of a fixed batch moved by at most 1.1e-3 of their value here (1.2e-4 to
# 2.1e-3 with the default 64 px encoder): 1% is the bound.
BF16_TOLERANCE = 1e-2


def test_bf16_encoders_keep_the_losses_within_1_percent_of_float32(agent_and_curl):
    agent, state = agent_and_curl
    half = dataclasses.replace(CURL_CONFIG, compute_dtype="bfloat16")
    actor, critic = sac.make_networks(6, agent.config, curl.make_encoder(half))
    # The same float32 params: only the encoders' compute dtype differs.
    agent16, state16 = agent.replace(actor=actor, critic=critic), state.replace(config=half)
    batch, key = _batch(jax.random.key(20)), jax.random.key(21)
    query, positive = (_crop(k, batch["obs"]["pixels"], None, 4) for k in jax.random.split(key))

    def losses(agent: sac.SACState, state: curl.CurlState) -> jax.Array:
        params = {"encoder": curl.query_params(agent), "w": state.w}
        return jnp.stack(
            [
                sac.critic_loss(agent.critic_params, agent, batch, key)[0],
                sac.actor_loss(agent.actor_params, agent, batch, key)[0],
                curl.contrastive_loss(params, state, query, positive)[0],
            ]
        )

    lowered = _jit(losses).lower(agent16, state16)
    assert "bf16" in lowered.as_text()  # the convs do run in bf16
    full, halved = (
        np.asarray(_jit(losses)(agent, state)),
        np.asarray(lowered.compile()(agent16, state16)),
    )
    assert not np.array_equal(full, halved)
    np.testing.assert_allclose(halved, full, rtol=BF16_TOLERANCE)


def test_the_policy_of_bf16_encoders_acts_in_float32(agent_and_curl):
    """The default trains its encoders in bf16 (`CurlConfig.compute_dtype`) and acts in float32
    (`sac.select_action`): the same params act as the float32 network does, to the bit."""
    agent, _ = agent_and_curl
    assert (curl.CurlConfig().update, curl.CurlConfig().compute_dtype) == ("joint", "bfloat16")
    half = dataclasses.replace(CURL_CONFIG, compute_dtype="bfloat16")
    actor, critic = sac.make_networks(6, agent.config, curl.make_encoder(half))
    agent16 = agent.replace(actor=actor, critic=critic)
    obs = _obs(jax.random.key(22))
    act = _jit(sac.select_action, static_argnums=3)
    for deterministic in (True, False):
        np.testing.assert_array_equal(
            act(agent16, obs, jax.random.key(23), deterministic),
            act(agent, obs, jax.random.key(23), deterministic),
        )
    learner = _jit(lambda a: a.actor.apply({"params": a.actor_params}, obs)[0])
    assert not np.array_equal(learner(agent16), learner(agent))  # the updates' actor is bf16


def test_an_asymmetric_critic_reads_the_state_and_the_actor_trains_the_encoder():
    """`TrainConfig.asymmetric_critic`: the critic has no pixel encoder and reads the true
    state; the actor loss trains the actor's encoder, which is also CURL's query encoder."""
    cfg = dataclasses.replace(SAC_CONFIG, share_encoder=False)

    def with_state(obs: dict[str, jax.Array]) -> dict[str, jax.Array]:
        lead = obs["joints"].shape[:-1]
        return {**obs, "tip": jnp.ones(lead + (3,)), "target": jnp.zeros(lead + (3,))}

    batch = _batch(jax.random.key(30), (2, B))
    batch["obs"], batch["next_obs"] = with_state(batch["obs"]), with_state(batch["next_obs"])

    @_jit
    def init(key):
        k1, k2 = jax.random.split(key)
        obs = with_state(_obs(jax.random.key(0)))
        critic_encoder = networks.ConcatEncoder(keys=networks.STATE_KEYS)
        agent = sac.init(k1, obs, 6, cfg, curl.make_encoder(CURL_CONFIG), critic_encoder)
        return agent, curl.init(k2, agent, CURL_CONFIG)

    agent, state = init(jax.random.key(31))
    assert networks.PIXEL_ENCODER not in agent.critic_params.get("encoder", {})
    assert _trees_equal(
        curl.query_params(agent), agent.actor_params["encoder"][networks.PIXEL_ENCODER]
    )
    one = jax.tree.map(lambda x: x[0], batch)
    grads, _ = _jit(jax.grad(sac.actor_loss, has_aux=True))(
        agent.actor_params, agent, one, jax.random.key(32)
    )
    assert any(np.any(g != 0) for g in _leaves(grads["encoder"]))
    # The critic's Q moves with the state alone, not with the frames.
    frames = {**one["obs"], "pixels": 255 - one["obs"]["pixels"]}
    q = _jit(agent.critic.apply)({"params": agent.critic_params}, one["obs"], one["action"])
    q_frames = _jit(agent.critic.apply)({"params": agent.critic_params}, frames, one["action"])
    np.testing.assert_array_equal(q, q_frames)

    new_agent, new_state, metrics = _jit(curl.update)(agent, state, batch, jax.random.key(33))
    assert all(np.isfinite(float(metrics[k])) for k in SAC_LOSS_KEYS + CURL_KEYS)
    encoder = new_agent.actor_params["encoder"][networks.PIXEL_ENCODER]
    assert not _trees_equal(encoder, agent.actor_params["encoder"][networks.PIXEL_ENCODER])
    assert _trees_equal(curl.query_params(new_agent), encoder)
    assert not _trees_equal(new_state.key_params, state.key_params)


def test_an_asymmetric_run_stores_the_state_its_critic_reads():
    trainer = dataclasses.replace(
        CURL_TRAINER, config=dataclasses.replace(CURL_TRAINER.config, asymmetric_critic=True)
    )
    assert trainer.obs_keys == ("joints", "pixels", "tip", "target")
    fresh = jax.eval_shape(trainer.init, jax.random.key(0))
    assert set(fresh.buffer.data["obs"]) == {"joints", "pixels", "tip", "target"}
    assert networks.PIXEL_ENCODER not in fresh.agent.critic_params.get("encoder", {})
    assert not fresh.agent.config.share_encoder
    # The epoch traces, its learn branch included (the critic's batch holds the state).
    after, metrics = jax.eval_shape(trainer.make_epoch(), fresh)
    assert jax.tree.structure(after) == jax.tree.structure(fresh)
    assert {"train/critic_loss", "train/curl_loss"} <= set(metrics)
    with pytest.raises(ValueError, match="asymmetric-critic.*learns from frames"):
        training.TrainConfig(pipeline="state", asymmetric_critic=True)


def test_a_joint_jittered_curl_epoch_traces():
    joint = dataclasses.replace(CURL_CONFIG, update="joint", colour_jitter=0.2)
    trainer = dataclasses.replace(CURL_TRAINER, curl_config=joint)
    fresh = jax.eval_shape(trainer.init, jax.random.key(0))
    after, metrics = jax.eval_shape(trainer.make_epoch(), fresh)
    assert jax.tree.structure(after) == jax.tree.structure(fresh)
    assert {"train/critic_loss", "train/curl_loss"} <= set(metrics)


def test_contrastive_step_alone_moves_key_encoder_by_tau(agent_and_curl):
    agent, state = agent_and_curl
    frames = _frames(jax.random.key(16))
    query, key = (_crop(k, frames, None, 4) for k in jax.random.split(jax.random.key(17)))
    new_agent, new_state, _ = _contrastive_step(agent, state, query, key)
    online = curl.query_params(new_agent)
    tau = CURL_CONFIG.key_tau
    moved = jax.tree.map(lambda n, t: n - t, new_state.key_params, state.key_params)
    step = jax.tree.map(lambda o, t: tau * (o - t), online, state.key_params)
    chex.assert_trees_all_close(moved, step, rtol=1e-5, atol=1e-7)
    # Only the pixel part of the critic moved; its Q heads are the critic loss's alone.
    assert _trees_equal(new_agent.critic_params["qs"], agent.critic_params["qs"])


def test_contrastive_loss_falls_on_a_fixed_batch(agent_and_curl):
    """Two +-2 px crops of the same smooth frames: InfoNCE drops well below chance, log(B)."""
    agent, state = agent_and_curl
    coarse = jax.random.uniform(jax.random.key(18), (B, 2, 4, 4, 3))
    frames = (jax.image.resize(coarse, (B, 2, SIZE, SIZE, 3), "linear") * 255).astype(jnp.uint8)
    step, crop = _contrastive_step, _crop
    losses = []
    for i in range(100):
        k1, k2 = jax.random.split(jax.random.key(100 + i))
        query, key = crop(k1, frames, None, 2), crop(k2, frames, None, 2)
        agent, state, metrics = step(agent, state, query, key)
        losses.append(float(metrics["train/curl_loss"]))
    assert np.mean(losses[-10:]) < 0.6 * np.log(B) < np.mean(losses[:10]), losses[::10]


# --- tiny training runs --------------------------------------------------------------------------


@dataclasses.dataclass
class Compiled:
    trainer: training.Trainer
    init: Callable[[jax.Array], training.TrainState]
    epoch: CountingJit


def _compile(trainer: training.Trainer) -> Compiled:
    return Compiled(
        trainer=trainer,
        init=_jit(trainer.init),
        epoch=CountingJit(trainer.make_epoch(), donate_argnums=0, compiler_options=FAST_COMPILE),
    )


def _assert_finite(metrics: dict[str, Any], keys: tuple[str, ...]) -> None:
    metrics = jax.device_get(metrics)
    bad = [k for k, v in metrics.items() if not np.all(np.isfinite(v))]
    assert not bad, f"{bad} not finite"
    missing = [k for k in keys if k not in metrics]
    assert not missing, f"no {missing} in {sorted(metrics)}"
    assert metrics["train/updating"] > 0, "no update ran: the learn branch went untested"


@pytest.fixture(scope="module")
def curl_run() -> tuple[Compiled, training.TrainState, training.TrainState]:
    """The compiled curl trainer, its fresh state and the state after two epochs."""
    compiled = _compile(CURL_TRAINER)
    fresh = compiled.init(jax.random.key(0))
    state = jax.tree.map(jnp.copy, fresh)
    for _ in range(2):
        state, metrics = compiled.epoch(state)
    _assert_finite(metrics, SAC_LOSS_KEYS + CURL_KEYS)
    return compiled, fresh, state


def test_curl_run_has_finite_losses_and_traces_once(curl_run):
    compiled, fresh, state = curl_run
    assert state.aux is not None and int(state.aux.step) == int(state.agent.step) > 0
    assert state.buffer.data["obs"]["pixels"].dtype == jnp.uint8
    assert "target" not in state.buffer.data["obs"]  # the ball position is never observed
    assert _trees_equal(state.agent.actor_params["encoder"], state.agent.critic_params["encoder"])
    assert not _trees_equal(state.aux.key_params, fresh.aux.key_params)
    # A state from another init has the same types and shapes: no retrace.
    compiled.epoch(compiled.init(jax.random.key(1)))
    assert compiled.epoch.traces == 1


def test_shift_step_is_a_sac_step_on_shifted_views(agent_and_curl):
    """Padding 0 leaves the batch as it is: the step is then SAC's own, on the same key (to
    float tolerance: two programs, fused apart); padding 4 shifts `obs` and `next_obs` each by
    its own offsets and changes nothing else."""
    agent, _ = agent_and_curl
    batch, key = _batch(jax.random.key(20)), jax.random.key(21)
    unshifted, _ = _jit(curl.shift_step, static_argnums=3)(agent, batch, key, 0)
    sac_step, _ = _jit(sac.gradient_step)(agent, batch, jax.random.split(key)[1])
    chex.assert_trees_all_close(unshifted, sac_step, rtol=1e-5, atol=1e-6)
    shifted, _ = _jit(curl.shift_step, static_argnums=3)(agent, batch, key, 4)
    with pytest.raises(AssertionError):
        chex.assert_trees_all_close(shifted, sac_step, rtol=1e-5, atol=1e-6)

    views = _jit(curl.crop_views, static_argnums=(3, 4))(*jax.random.split(key), batch, None, 4)
    for part in ("obs", "next_obs"):
        assert views[part]["pixels"].shape == batch[part]["pixels"].shape
        assert not np.array_equal(views[part]["pixels"], batch[part]["pixels"])
        np.testing.assert_array_equal(views[part]["joints"], batch[part]["joints"])
    for field in ("action", "reward", "terminal"):
        np.testing.assert_array_equal(views[field], batch[field])
    # Independent offsets: the same frames in obs and next_obs are not shifted alike.
    same = {**batch, "next_obs": batch["obs"]}
    views = _jit(curl.crop_views, static_argnums=(3, 4))(*jax.random.split(key), same, None, 4)
    assert not np.array_equal(views["obs"]["pixels"], views["next_obs"]["pixels"])


@pytest.fixture(scope="module")
def image_runs() -> dict[str, tuple[training.TrainState, dict[str, Any]]]:
    """One epoch of `image` and of `image-aug` from the same fresh state."""
    runs = {}
    for name in ("image", "image-aug"):
        trainer = dataclasses.replace(
            IMAGE_TRAINER, config=dataclasses.replace(IMAGE_TRAINER.config, pipeline=name)
        )
        compiled = _compile(trainer)
        runs[name] = compiled.epoch(compiled.init(jax.random.key(2)))
    return runs


def test_image_run_has_finite_losses(image_runs):
    state, metrics = image_runs["image"]
    assert state.aux is None
    assert "pixel_encoder" in state.agent.critic_params["encoder"]
    _assert_finite(metrics, SAC_LOSS_KEYS)
    assert not any(k in metrics for k in CURL_KEYS)
    assert int(state.agent.step) > 0
    assert _trees_equal(state.agent.actor_params["encoder"], state.agent.critic_params["encoder"])


def test_image_aug_differs_from_image_only_in_what_it_learns_from(image_runs):
    """Same network, acting on whole frames (the shifts' centre view, curl.center_crop); the
    envs, actions and buffer of an epoch are image's until its first update, then the learned
    weights part."""
    image, aug = get_pipeline("image"), get_pipeline("image-aug")
    assert aug.make_encoder() == image.make_encoder() and aug.shift > 0 and not image.shift
    assert aug.make_encoder().pixel_encoder.crop_size is None
    (plain, _), (shifted, metrics) = image_runs["image"], image_runs["image-aug"]
    _assert_finite(metrics, SAC_LOSS_KEYS)
    assert shifted.aux is None
    warm = SAC_CONFIG.min_replay_size // IMAGE_TRAINER.config.num_envs  # steps before updates
    first = lambda state: jax.tree.map(lambda x: np.asarray(x[:warm]), state.buffer.data)  # noqa: E731
    assert _trees_equal(first(plain), first(shifted))
    assert not _trees_equal(plain.agent.critic_params, shifted.agent.critic_params)


def test_curl_checkpoint_restores_and_evaluates(curl_run, tmp_path):
    compiled, _, state = curl_run
    directory = checkpoint.checkpoint_dir(tmp_path)
    config = {"train": dataclasses.asdict(CURL_TRAINER.config)}
    with checkpoint.CheckpointSaver(directory) as saver:
        saver.save(2, state, config)
    abstract = checkpoint.abstract_state(jax.eval_shape(CURL_TRAINER.init, jax.random.key(0)))
    restored, _, step = checkpoint.restore(directory, abstract)
    assert step == 2
    assert jax.tree.structure(restored) == jax.tree.structure(state)
    assert _trees_equal(restored, state)

    keys, vec = CURL_TRAINER.pipeline.obs_keys, CURL_TRAINER.make_vec(2)

    def evaluate(agent, key):
        policy = sac.make_policy(agent, keys)
        return evaluation.make_evaluate(vec, policy, record_frames=True)(key)

    evaluate = _jit(evaluate)
    key = jax.random.key(3)
    # Committed to the device, as restored arrays are: jit compiles a committed and an
    # uncommitted argument (the epoch's output) separately, a second compile of the same trace.
    trained = jax.device_put(state.agent, jax.devices()[0])
    out, expected = evaluate(restored.agent, key), evaluate(trained, key)
    assert out["pixels"].shape == (ENV_CONFIG.episode_length, 2, 2, SIZE, SIZE, 3)
    assert np.all(np.isfinite(np.asarray(out["final_distance"])))
    np.testing.assert_array_equal(out["final_distance"], expected["final_distance"])
