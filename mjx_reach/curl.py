"""CURL: contrastive unsupervised representations for RL (Laskin, Srinivas, Abbeel 2020), the
paper's fourth pipeline, as pure functions over a `CurlState` pytree.

Per gradient step, on a replay batch whose frames are uint8 `(B, 2, H, W, 3)` (front, wrist):

    views:   o_q = crop(o), o_k = crop'(o), o'_q = crop''(o')   three independent random crops
    SAC:     critic, actor, temperature and target steps on (o_q, a, r, o'_q)  (sac.gradient_step)
    CURL:    q = f_theta(o_q),  k = sg(f_xi(o_k)),  logits_ij = q_i^T W k_j - max_j q_i^T W k_j
             L = -mean_i log softmax(logits_i)_i      (InfoNCE, the positive of row i is column i)
             (theta, W) <- Adam step on L;  xi <- tau_k theta + (1 - tau_k) xi   (momentum encoder)

`f_theta` is the critic's own conv encoder (params `critic_params["encoder"]["pixel_encoder"]`), so
the encoder learns from the critic loss and the contrastive loss; the actor reads a stop-gradient
copy of it (`SACConfig.share_encoder`), refreshed after every CURL step. As in the CURL code, the
contrastive loss has its own optimizer step after the SAC step, over the encoder and W. Where the
critic reads the true state instead (`TrainConfig.asymmetric_critic`), `f_theta` is the actor's
encoder, trained by the actor loss and the contrastive loss.

Differences from the CURL code, on purpose: the momentum key encoder `f_xi` is kept here
(`CurlState.key_params`) apart from the target critic's encoder, which follows SAC's Polyak
average like the rest of the target critic (CURL shares them and moves the target encoder at
0.05); one Adam over (encoder, W) instead of two over overlapping parameter sets; the actor copies
the whole encoder (CURL ties only the convs and trains an actor-owned dense layer).

Random crop: each frame is edge-padded by `pad` pixels and a `crop_size` window is cut at a
random offset (`jax.lax.dynamic_slice`, vmapped with one key per frame; both cameras of a frame
share the offset, as for the stacked (H, W, 6) image). The default pads 4 and crops back to the
frame size (DrQ's +-4 px shift; 64 -> 64): the encoder sees whole frames when acting, which is
exactly the centre crop of the padded frame, and the ball can be anywhere in the frame. Setting
`pad=0, crop_size=56` gives CURL's crop from a larger render instead (64 -> 56); the encoder then
centre-crops whole frames to 56 when acting (`networks.ConvEncoder.crop_size`).

That is CURL's own order, `CurlConfig.update="separate"`. The default, `update="joint"`,
encodes each view once per step (`sac.encode_once_step`, DrQ-v2's order): InfoNCE on the query
view's features is added to the critic loss, so one backward pass trains the encoder (with the
critic's Adam) and W (with CURL's); the actor reads the detached features of before the critic
step, and for the target the actor and the target heads both read the online features of the
next frames. 3 forward passes and 1 backward instead of 5 and 2. With the default bf16 encoders
(`CurlConfig.compute_dtype`) the card's epoch ran 2.16x CURL's updates/s on an H100, and its 3
seeds learned as CURL's order does (docs/PERFORMANCE.md); the policy acts in float32
(`sac.select_action`).

`CurlConfig.colour_jitter` shifts each view's colours on its own (SimCLR's colour distortion),
so that under colour randomisation InfoNCE cannot match views by their shared colours.

The same shift without the contrastive loss (`shift_update`, DrQ's augmentation alone) trains
the `image-aug` pipeline.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Literal

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjx_reach import networks, sac

Metrics = dict[str, jax.Array]


def _named(field: str) -> str:
    """A `CurlConfig` field as train.py's flag and its Python name, for error messages."""
    return f"--curl.{field.replace('_', '-')} (CurlConfig.{field})"


@dataclasses.dataclass(frozen=True)
class CurlConfig:
    """CURL encoder, augmentation and contrastive update. Frozen and JSON-able (checkpoints)."""

    encoder: Literal["paper", "curl"] = "paper"
    """`paper`: 2 convs (stride 2, 1) + 1 dense to `latent_dim` (the paper's CURL encoder);
    `curl`: CURL's own 4 convs (stride 2, 1, 1, 1) + dense."""
    num_filters: int = 32
    """Channels of every conv layer."""
    latent_dim: int = 50
    """Width of the encoder output, the contrastive latent and the SAC features (+ joints)."""
    layer_norm_tanh: bool = True
    """LayerNorm + tanh on the latent (CURL's encoder head)."""
    pad: int = 4
    """Edge padding (px) of each frame before the random crop."""
    crop_size: int | None = None
    """Side of the random crop; None: the frame size (pad and crop back, DrQ's shift)."""
    lr: float = 1e-3
    """Adam learning rate of the contrastive step over the encoder and W (CURL's encoder_lr)."""
    key_tau: float = 0.05
    """Momentum (EMA) step size of the key encoder (CURL's encoder_tau)."""
    colour_jitter: float = 0.0
    """Half-width of a random offset added to each rgb channel of every view (full range 1; one
    draw per frame, both cameras alike; clipped): SimCLR's colour distortion. Under colour
    randomisation (`--randomize`) two crops of one frame share its colours while other frames'
    differ, so InfoNCE can tell frames apart by colour alone; jittering each view on its own
    takes that cue away. 0: off (CURL's crops alone)."""
    update: Literal["separate", "joint"] = "joint"
    """`joint` (default): one step that encodes each view once (`sac.encode_once_step`, DrQ-v2's
    order): InfoNCE is added to the critic loss, so the encoder takes one Adam step (the
    critic's) on both gradients and W its own; the actor reuses the critic's features, and the
    target reads the online encoder's features of the next frames. 3 encoder forward passes and
    1 backward per step instead of 5 and 2. `separate`: CURL's code, a SAC step then a
    contrastive Adam step of (encoder, W) on the re-encoded query view."""
    compute_dtype: Literal["float32", "bfloat16"] = "bfloat16"
    """Dtype the encoder's convs and dense layer compute in during the updates (all its copies:
    the critic's, the actor's, the target's and the key encoder); params, LayerNorm, features
    and every loss stay float32 (`networks.ConvEncoder.compute_dtype`), and the policy acts in
    float32 (`sac.select_action`). `float32`: the paper's and CURL's arithmetic throughout."""

    def __post_init__(self) -> None:
        if self.encoder not in ("paper", "curl"):
            raise ValueError(f"{_named('encoder')} must be 'paper' or 'curl', got {self.encoder!r}")
        for name in ("num_filters", "latent_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{_named(name)} must be >= 1, got {getattr(self, name)}")
        if self.pad < 0:
            raise ValueError(f"{_named('pad')} must be >= 0, got {self.pad}")
        if self.crop_size is not None and self.crop_size < 1:
            raise ValueError(f"{_named('crop_size')} must be >= 1 or None, got {self.crop_size}")
        if not 0.0 < self.key_tau <= 1.0:
            raise ValueError(f"{_named('key_tau')} must be in (0, 1], got {self.key_tau}")
        if self.lr <= 0:
            raise ValueError(f"{_named('lr')} must be > 0, got {self.lr}")
        if not 0.0 <= self.colour_jitter <= 1.0:
            raise ValueError(
                f"{_named('colour_jitter')} must be in [0, 1], got {self.colour_jitter}"
            )
        if self.update not in ("separate", "joint"):
            raise ValueError(
                f"{_named('update')} must be 'separate' or 'joint', got {self.update!r}"
            )
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(
                f"{_named('compute_dtype')} must be 'float32' or 'bfloat16', got "
                f"{self.compute_dtype!r}"
            )

    @property
    def strides(self) -> tuple[int, ...]:
        return (2, 1) if self.encoder == "paper" else (2, 1, 1, 1)

    def check_frames(self, image_size: int) -> None:
        """ValueError unless a crop of `crop_size` fits `image_size` frames (so acting can
        centre-crop whole frames to what training sees) and the convs leave >= 1 pixel."""
        size = image_size if self.crop_size is None else self.crop_size
        if size > image_size:
            raise ValueError(
                f"{_named('crop_size')} {size} must be <= the {image_size} px frames "
                f"(pad {self.pad})"
            )
        for stride in self.strides:
            size = (size - 3) // stride + 1
        if size < 1:
            raise ValueError(
                f"{image_size} px frames are too small for the {self.encoder!r} encoder's convs"
            )


def make_pixel_encoder(cfg: CurlConfig) -> networks.ConvEncoder:
    """The conv encoder `f` of frames `(..., 2, H, W, 3)` uint8 -> latent `(..., latent_dim)`."""
    return networks.ConvEncoder(
        filters=(cfg.num_filters,) * len(cfg.strides),
        strides=cfg.strides,
        hidden_sizes=(),
        features=cfg.latent_dim,
        layer_norm_tanh=cfg.layer_norm_tanh,
        crop_size=cfg.crop_size,
        compute_dtype=cfg.compute_dtype,
    )


def make_encoder(cfg: CurlConfig = CurlConfig()) -> networks.PixelStateEncoder:
    """SAC's encoder for the curl pipeline: concat(f(pixels), joints)."""
    return networks.PixelStateEncoder(pixel_encoder=make_pixel_encoder(cfg), keys=("joints",))


# ---- augmentation -------------------------------------------------------------------------------


def _pad_frames(images: jax.Array, pad: int) -> jax.Array:
    """Edge-pad the H and W axes (-3, -2) of `(..., H, W, C)` by `pad` on each side."""
    if pad == 0:
        return images
    widths = [(0, 0)] * (images.ndim - 3) + [(pad, pad), (pad, pad), (0, 0)]
    return jnp.pad(images, widths, mode="edge")


def _crop_at(image: jax.Array, top: jax.Array, left: jax.Array, size: int) -> jax.Array:
    """The `size` x `size` window of one frame `(..., H, W, C)` at (top, left)."""
    lead = image.ndim - 3
    starts = (0,) * lead + (top, left, 0)
    return jax.lax.dynamic_slice(image, starts, image.shape[:lead] + (size, size, image.shape[-1]))


def random_crop(key: jax.Array, images: jax.Array, size: int | None, pad: int) -> jax.Array:
    """Pad by edge, then a random `size` x `size` window per frame (one key per frame).

    Args:
        key: PRNG key, split into one key per leading index.
        images: `(N, ..., H, W, C)`; axes between N and H (e.g. the 2 cameras) share the offset.
        size: side of the crop; None: H (pad and crop back).
        pad: edge padding on each side of H and W.

    Returns:
        `(N, ..., size, size, C)`, same dtype.
    """
    height, width = images.shape[-3], images.shape[-2]
    size = height if size is None else size
    span_h, span_w = height + 2 * pad - size, width + 2 * pad - size
    if min(span_h, span_w) < 0:
        raise ValueError(f"crop {size} does not fit {height}x{width} frames padded by {pad}")
    padded = _pad_frames(images, pad)
    keys = jax.random.split(key, images.shape[0])

    def one(k: jax.Array, image: jax.Array) -> jax.Array:
        k_top, k_left = jax.random.split(k)
        top = jax.random.randint(k_top, (), 0, span_h + 1)
        left = jax.random.randint(k_left, (), 0, span_w + 1)
        return _crop_at(image, top, left, size)

    return jax.vmap(one)(keys, padded)


def center_crop(images: jax.Array, size: int | None, pad: int) -> jax.Array:
    """The window `random_crop` centres on: the middle offset of the padded frame.

    For `size <= H` this equals the centre crop of the unpadded frame (the encoder's acting path,
    `networks.center_crop`); with `size = H` it is the frame itself.
    """
    height, width = images.shape[-3], images.shape[-2]
    size = height if size is None else size
    padded = _pad_frames(images, pad)
    top, left = (height + 2 * pad - size) // 2, (width + 2 * pad - size) // 2
    return padded[..., top : top + size, left : left + size, :]


def crop_views(
    key: jax.Array, next_key: jax.Array, batch: sac.Batch, size: int | None, pad: int
) -> dict[str, Any]:
    """`batch` with a random crop (`random_crop`) of every frame of `obs` (from `key`) and of
    `next_obs` (from `next_key`), independent of each other; everything else as it was."""
    obs = {**batch["obs"], "pixels": random_crop(key, batch["obs"]["pixels"], size, pad)}
    next_pixels = random_crop(next_key, batch["next_obs"]["pixels"], size, pad)
    next_obs = {**batch["next_obs"], "pixels": next_pixels}
    return {**batch, "obs": obs, "next_obs": next_obs}


def colour_jitter(key: jax.Array, frames: jax.Array, amount: float) -> jax.Array:
    """`(N, ..., H, W, 3)` uint8 frames, each frame's rgb channels shifted by its own
    U(-amount, amount) of the full range (the axes between N and H alike), rounded and clipped."""
    shape = frames.shape[:1] + (1,) * (frames.ndim - 2) + frames.shape[-1:]
    offset = jax.random.uniform(key, shape, minval=-amount, maxval=amount) * 255.0
    shifted = jnp.round(frames.astype(jnp.float32) + offset)
    return jnp.clip(shifted, 0.0, 255.0).astype(jnp.uint8)


def augment(key: jax.Array, batch: sac.Batch, cfg: CurlConfig) -> tuple[dict[str, Any], jax.Array]:
    """Three independent crops: the query view of `obs` and of `next_obs` (for SAC and InfoNCE)
    and the key view of `obs`, each then colour-jittered on its own (`CurlConfig.colour_jitter`).
    Returns the augmented batch and the key view `(B, 2, S, S, 3)`."""
    k_query, k_next, k_key = jax.random.split(key, 3)
    positive = random_crop(k_key, batch["obs"]["pixels"], cfg.crop_size, cfg.pad)
    views = crop_views(k_query, k_next, batch, cfg.crop_size, cfg.pad)
    if cfg.colour_jitter > 0:
        # From a stream of its own: the crops are those of the same key without jitter.
        k_obs, k_next_obs, k_positive = jax.random.split(jax.random.fold_in(key, 1), 3)
        positive = colour_jitter(k_positive, positive, cfg.colour_jitter)
        for name, k in (("obs", k_obs), ("next_obs", k_next_obs)):
            pixels = colour_jitter(k, views[name]["pixels"], cfg.colour_jitter)
            views[name] = {**views[name], "pixels": pixels}
    return views, positive


def shift_step(
    agent: sac.SACState, batch: sac.Batch, key: jax.Array, pad: int
) -> tuple[sac.SACState, Metrics]:
    """DrQ's augmentation without CURL's loss: one SAC step on `batch` (B, ...) whose `obs` and
    `next_obs` frames are each padded by `pad` and cropped back at a random offset."""
    crop_key, sac_key = jax.random.split(key)
    batch = crop_views(*jax.random.split(crop_key), batch, None, pad)
    return sac.gradient_step(agent, batch, sac_key)


def shift_update(
    agent: sac.SACState, batch: sac.Batch, key: jax.Array, pad: int
) -> tuple[sac.SACState, Metrics]:
    """`sac.update` of `shift_step`s over a (G, B, ...) batch: the crops are cut inside the scan,
    one step's views at a time (the `image-aug` pipeline)."""
    return sac.update(agent, batch, key, step=functools.partial(shift_step, pad=pad))


# ---- InfoNCE and the momentum encoder -----------------------------------------------------------


def info_nce_logits(query: jax.Array, key: jax.Array, w: jax.Array) -> jax.Array:
    """Bilinear similarities `q_i^T W k_j` minus each row's max: `(B, Z), (B, Z), (Z, Z) -> (B, B)`.

    The row max carries no gradient (it cancels in the softmax); subtracting it keeps exp finite.
    """
    logits = query @ (w @ key.T)  # (B, B)
    return logits - jax.lax.stop_gradient(jnp.max(logits, axis=1, keepdims=True))


def info_nce_loss(logits: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Cross-entropy of each row against label `i` (its own positive), (masked) mean over rows."""
    labels = jnp.arange(logits.shape[0])
    per_row = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
    if mask is None:
        return jnp.mean(per_row)
    return jnp.sum(per_row * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def ema_update(online: Any, target: Any, tau: float) -> Any:
    """Momentum update `target <- tau * online + (1 - tau) * target`, leaf by leaf."""
    return optax.incremental_update(online, target, step_size=tau)


# ---- state and update ---------------------------------------------------------------------------


@struct.dataclass
class CurlState:
    """What CURL learns besides SAC: the momentum key encoder, W and their optimizer.

    The query encoder is not here: it is the critic's (`critic_params["encoder"]
    ["pixel_encoder"]` of the `SACState`), or the actor's with a critic of the true state, so
    one copy of it is trained by both losses.
    """

    key_params: Any
    """Momentum (key) encoder params, same tree as the query encoder."""
    w: jax.Array
    """(latent_dim, latent_dim) bilinear similarity."""
    opt_state: optax.OptState
    """Adam over `{"encoder": query encoder params, "w": w}` (`update="joint"`: `{"w": w}`; the
    critic's Adam steps the encoder)."""
    step: jax.Array
    """Contrastive steps taken (int32)."""
    config: CurlConfig = struct.field(pytree_node=False)


def make_optimizer(cfg: CurlConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.lr)


def _query_owner(agent: sac.SACState) -> str:
    """The params that hold the query encoder: the critic's, or the actor's where the critic
    reads the true state (`TrainConfig.asymmetric_critic`) and has no pixel encoder."""
    if networks.PIXEL_ENCODER in agent.critic_params.get("encoder", {}):
        return "critic_params"
    return "actor_params"


def query_params(agent: sac.SACState) -> Any:
    """The pixel encoder params CURL trains (the query encoder): the critic's, else the actor's."""
    encoder = getattr(agent, _query_owner(agent)).get("encoder", {})
    if networks.PIXEL_ENCODER not in encoder:
        raise ValueError(
            "CURL needs a critic or actor encoder with a pixel part under "
            f"params['encoder'][{networks.PIXEL_ENCODER!r}] (networks.PixelStateEncoder)"
        )
    return encoder[networks.PIXEL_ENCODER]


def init(key: jax.Array, agent: sac.SACState, cfg: CurlConfig = CurlConfig()) -> CurlState:
    """Key encoder = a copy of the query encoder; W ~ U[0, 1) as in the CURL code."""
    encoder = query_params(agent)
    if cfg.update == "joint" and _query_owner(agent) != "critic_params":
        raise ValueError(
            f"{_named('update')} 'joint' adds InfoNCE to the critic loss, so it needs the "
            "critic's pixel encoder; a critic of the true state (--asymmetric-critic) has none: "
            "use --curl.update separate"
        )
    w = jax.random.uniform(key, (cfg.latent_dim, cfg.latent_dim), jnp.float32)
    trained = {"w": w} if cfg.update == "joint" else {"encoder": encoder, "w": w}
    return CurlState(
        key_params=encoder,
        w=w,
        opt_state=make_optimizer(cfg).init(trained),
        step=jnp.zeros((), jnp.int32),
        config=cfg,
    )


def _with_query_params(agent: sac.SACState, encoder: Any) -> sac.SACState:
    """`agent` with a new query encoder, copied into the actor when it shares the critic's."""
    owner = _query_owner(agent)
    params = getattr(agent, owner)
    new_encoder = {**params["encoder"], networks.PIXEL_ENCODER: encoder}
    agent = agent.replace(**{owner: {**params, "encoder": new_encoder}})
    if owner == "critic_params" and agent.config.share_encoder:
        agent = agent.replace(actor_params={**agent.actor_params, "encoder": new_encoder})
    return agent


def _info_nce(
    query: jax.Array, key: jax.Array, w: jax.Array, mask: jax.Array | None
) -> tuple[jax.Array, Metrics]:
    """InfoNCE of `(B, Z)` queries against their keys, and the share of rows ranked right."""
    logits = info_nce_logits(query, key, w)
    loss = info_nce_loss(logits, mask)
    hit = (jnp.argmax(logits, axis=1) == jnp.arange(logits.shape[0])).astype(jnp.float32)
    accuracy = jnp.mean(hit) if mask is None else jnp.sum(hit * mask) / jnp.maximum(mask.sum(), 1)
    return loss, {"train/curl_loss": loss, "train/curl_accuracy": accuracy}


def contrastive_loss(
    params: dict[str, Any],
    state: CurlState,
    query_obs: jax.Array,
    key_obs: jax.Array,
    mask: jax.Array | None = None,
) -> tuple[jax.Array, Metrics]:
    """InfoNCE of query view against key view.

    Args:
        params: `{"encoder": query encoder params, "w": W}` (what the gradient is taken over).
        state: supplies the key encoder.
        query_obs, key_obs: `(B, 2, S, S, 3)` uint8, two crops of the same frames.
        mask: optional `(B,)` row weights.
    """
    encoder = make_pixel_encoder(state.config)
    query = encoder.apply({"params": params["encoder"]}, query_obs)  # (B, Z)
    key = jax.lax.stop_gradient(encoder.apply({"params": state.key_params}, key_obs))
    return _info_nce(query, key, params["w"], mask)


def contrastive_step(
    agent: sac.SACState,
    state: CurlState,
    query_obs: jax.Array,
    key_obs: jax.Array,
    mask: jax.Array | None = None,
) -> tuple[sac.SACState, CurlState, Metrics]:
    """One Adam step of InfoNCE over (query encoder, W), then the key encoder's EMA step."""
    tx = make_optimizer(state.config)
    params = {"encoder": query_params(agent), "w": state.w}
    grads, metrics = jax.grad(contrastive_loss, has_aux=True)(
        params, state, query_obs, key_obs, mask
    )
    updates, opt_state = tx.update(grads, state.opt_state, params)
    params = optax.apply_updates(params, updates)
    state = state.replace(
        key_params=ema_update(params["encoder"], state.key_params, state.config.key_tau),
        w=params["w"],
        opt_state=opt_state,
        step=state.step + 1,
    )
    return _with_query_params(agent, params["encoder"]), state, metrics


def gradient_step(
    agent: sac.SACState, state: CurlState, batch: sac.Batch, key: jax.Array
) -> tuple[sac.SACState, CurlState, Metrics]:
    """Crop, one SAC step on the query views, then one contrastive step (a (B, ...) batch)."""
    if state.config.update == "joint":
        return joint_gradient_step(agent, state, batch, key)
    crop_key, sac_key = jax.random.split(key)
    batch, positive = augment(crop_key, batch, state.config)
    agent, metrics = sac.gradient_step(agent, batch, sac_key)
    agent, state, curl_metrics = contrastive_step(
        agent, state, batch["obs"]["pixels"], positive, batch.get("mask")
    )
    return agent, state, {**metrics, **curl_metrics}


def joint_gradient_step(
    agent: sac.SACState, state: CurlState, batch: sac.Batch, key: jax.Array
) -> tuple[sac.SACState, CurlState, Metrics]:
    """`update="joint"`: crop, then one `sac.encode_once_step` with InfoNCE added to the critic
    loss on the query view's features; W's Adam step, then the key encoder's EMA step."""
    cfg = state.config
    crop_key, sac_key = jax.random.split(key)
    batch, positive = augment(crop_key, batch, cfg)
    encoder = make_pixel_encoder(cfg)
    keys = jax.lax.stop_gradient(encoder.apply({"params": state.key_params}, positive))
    mask = batch.get("mask")

    def info_nce(w: jax.Array, features: jax.Array) -> tuple[jax.Array, Metrics]:
        # PixelStateEncoder's features: the pixel latent first, then the joints.
        return _info_nce(features[..., : cfg.latent_dim], keys, w, mask)

    agent, w_grad, metrics = sac.encode_once_step(agent, batch, sac_key, state.w, info_nce)
    params = {"w": state.w}
    updates, opt_state = make_optimizer(cfg).update({"w": w_grad}, state.opt_state, params)
    state = state.replace(
        key_params=ema_update(query_params(agent), state.key_params, cfg.key_tau),
        w=optax.apply_updates(params, updates)["w"],
        opt_state=opt_state,
        step=state.step + 1,
    )
    return agent, state, metrics


def update(
    agent: sac.SACState, state: CurlState, batch: sac.Batch, key: jax.Array
) -> tuple[sac.SACState, CurlState, Metrics]:
    """G CURL-SAC gradient steps over a (G, B, ...) batch by `lax.scan`; metrics averaged.

    Crops are cut inside the scan, so only one step's views are in memory at a time.
    """
    num_steps = jax.tree.leaves(batch)[0].shape[0]
    keys = jax.random.split(key, num_steps)

    def body(carry, xs):
        agent, state = carry
        agent, state, metrics = gradient_step(agent, state, *xs)
        return (agent, state), metrics

    (agent, state), metrics = jax.lax.scan(body, (agent, state), (batch, keys))
    return agent, state, jax.tree.map(jnp.mean, metrics)
