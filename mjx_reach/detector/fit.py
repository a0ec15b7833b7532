"""SSD's multibox loss and the detector's training step, on freshly simulated frames.

The loss is SSD's: softmax cross-entropy over hard-mined negatives (3:1) and positives plus
smooth-L1 on the positives' encoded offsets, divided by the number of matches. A training chunk
is one `lax.scan` of steps, each on a new batch rendered inside the same jit (`data.py`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjx_reach.detector.boxes import default_boxes, match
from mjx_reach.detector.config import DetectorConfig, FitConfig
from mjx_reach.detector.data import Batch, make_dataset_batch
from mjx_reach.detector.model import SSDLite, init_params


@struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    step: jax.Array


def make_optimizer(cfg: FitConfig) -> optax.GradientTransformation:
    lr: float | optax.Schedule = cfg.learning_rate
    if cfg.decay_steps > 0:
        lr = optax.warmup_cosine_decay_schedule(
            0.0,
            cfg.learning_rate,
            warmup_steps=max(1, cfg.decay_steps // 50),
            decay_steps=cfg.decay_steps,
            end_value=cfg.learning_rate * 0.01,
        )
    if cfg.weight_decay > 0:
        opt = optax.adamw(lr, weight_decay=cfg.weight_decay)
    else:
        opt = optax.adam(lr)
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), opt)


def init_train_state(cfg: DetectorConfig, key: jax.Array) -> TrainState:
    params = init_params(cfg.model, key)
    return TrainState(
        params=params,
        opt_state=make_optimizer(cfg.fit).init(params),
        step=jnp.zeros((), jnp.int32),
    )


def ssd_loss(
    cfg: DetectorConfig, logits: jax.Array, offsets: jax.Array, batch: Batch
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """SSD's multibox loss of predictions `logits (B, P, 3)`, `offsets (B, P, 4)` on `batch`.

    `(L_conf + alpha L_loc) / N` with N the matched default boxes of the whole batch; L_conf is
    the softmax cross-entropy over the positives and the `neg_pos_ratio` x hardest negatives of
    each frame; L_loc is smooth-L1 on the positives' encoded offsets.
    """
    fit = cfg.fit
    priors = jnp.asarray(default_boxes(cfg.model))
    labels, targets = jax.vmap(
        lambda b, lab, v: match(b, lab, v, priors, fit.iou_threshold, cfg.model.variances)
    )(batch.boxes, batch.labels, batch.valid)  # (B, P), (B, P, 4)
    pos = labels > 0
    num_pos = jnp.sum(pos, axis=1)  # (B,)
    logp = jax.nn.log_softmax(logits, axis=-1)
    ce = -jnp.take_along_axis(logp, labels[..., None], axis=-1)[..., 0]  # (B, P)
    # Hard negatives: the background boxes the net is most wrong about, per frame.
    neg_score = jax.lax.stop_gradient(jnp.where(pos, -jnp.inf, ce))
    num_neg = jnp.maximum(fit.neg_pos_ratio * num_pos, fit.min_negatives).astype(jnp.int32)
    num_neg = jnp.minimum(num_neg, neg_score.shape[1] - num_pos)
    # The num_neg-th largest loss of each frame (one sort; ties may keep a few more).
    kth = jnp.take_along_axis(-jnp.sort(-neg_score, axis=1), num_neg[:, None] - 1, axis=1)
    neg = (neg_score >= kth) & ~pos & (num_neg[:, None] > 0)
    conf = jnp.sum(jnp.where(pos | neg, ce, 0.0))
    loc = jnp.sum(jnp.where(pos[..., None], optax.huber_loss(offsets, targets, delta=1.0), 0.0))
    n = jnp.maximum(jnp.sum(num_pos), 1).astype(jnp.float32)
    loss = (conf + fit.loc_weight * loc) / n
    metrics = {
        "train/loss": loss,
        "train/conf_loss": conf / n,
        "train/loc_loss": loc / n,
        "train/matches_per_frame": jnp.mean(num_pos.astype(jnp.float32)),
    }
    return loss, metrics


def make_train_step(cfg: DetectorConfig) -> Callable[[TrainState, Batch], tuple[TrainState, dict]]:
    """Pure `train_step(state, batch) -> (state, metrics)`: one Adam step on the SSD loss."""
    model, opt = SSDLite(cfg.model), make_optimizer(cfg.fit)

    def loss_fn(params, batch):
        logits, offsets = model.apply({"params": params}, batch.images)
        return ssd_loss(cfg, logits, offsets, batch)

    def train_step(state: TrainState, batch: Batch) -> tuple[TrainState, dict]:
        grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, batch)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics["train/grad_norm"] = optax.tree.norm(grads)
        return state.replace(params=params, opt_state=opt_state, step=state.step + 1), metrics

    return train_step


def make_train_chunk(
    cfg: DetectorConfig, batch_size: int, num_steps: int
) -> Callable[[TrainState, jax.Array], tuple[TrainState, dict]]:
    """Jitted `chunk(state, key) -> (state, metrics)`: `num_steps` train steps, each on a fresh
    batch of `batch_size` generated frames, as one `lax.scan` (state donated; metrics averaged)."""
    train_step = make_train_step(cfg)

    def body(state, key):
        return train_step(state, make_dataset_batch(key, batch_size, cfg))

    def chunk(state, key):
        state, metrics = jax.lax.scan(body, state, jax.random.split(key, num_steps))
        return state, jax.tree.map(jnp.mean, metrics)

    return jax.jit(chunk, donate_argnums=0)
