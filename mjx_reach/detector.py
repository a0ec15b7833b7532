"""MobileNet-SSD-lite detector of the robot's head and the ball on the front camera.

SSD (Liu et al. 2016, "SSD: Single Shot MultiBox Detector"), as the paper's first and second
pipelines use it: a MobileNet backbone (Howard et al. 2017) of depthwise-separable convolutions,
with SSD-lite predictors (a depthwise 3x3 then a pointwise 1x1, MobileNetV2's SSDLite) on feature
maps of stride 2, 4 and 8 (32x32, 16x16 and 8x8 for 64x64 frames), because the ball is only
3-5 px wide and the head 5-15 px. Classes: 0 background, 1 head (the union box of the geoms
`head`, `finger_left`, `finger_right`), 2 ball.

Training is SSD's: default boxes are matched to the ground truth by IoU (>= 0.5, plus the best
default box of every object even below 0.5, which the tiny ball needs), offsets are encoded with
variances 0.1 (centre) / 0.2 (size), the loss is softmax cross-entropy over hard-mined negatives
(3:1) and positives plus smooth-L1 on the positives' offsets, divided by the number of matches.
Inference decodes the offsets and runs a fixed-size greedy NMS per class, so every shape is
static and the whole detector jits and vmaps over envs.

Data come from the simulator itself: random arm poses and ball positions, rendered with the JAX
ray caster (`mjx_reach.render`) inside jit; the labels are the min/max pixel extents of each
class's pixels in the per-pixel geom-id segmentation, so they are exact; an object with fewer
than `min_pixels` pixels (hidden or out of view) is marked invalid, never invented.

`python -m mjx_reach.detector train --steps N --batch-size B --out DIR` trains one, saves an
Orbax checkpoint in DIR/checkpoints and reports AP@0.5 per class and the ball-centre error on
held-out frames; `python -m mjx_reach.detector eval --detector DIR` scores a saved one again on
the same frames, and `load_detector(DIR)` reads it back.

Measured on a 2-core CPU (batch 32, lr 3e-3 with cosine decay, 1024 held-out nominal frames):
alpha 1.0, 2000 steps (268 s): AP@0.5 head 0.853, ball 0.954, median ball-centre error 0.18 px;
alpha 0.5, 3000 steps (383 s): head 0.764, ball 0.956, 0.19 px. The misses are mostly partial
views of a few pixels (boxes under ~15 px^2). The targets (AP >= 0.95 for both, <= 1 px) take a
longer GPU run: alpha 1.0, `--steps 20000 --batch-size 256` on one H100 gave head 0.985, ball
0.988, 0.06 px on 4,096 frames (docs/RESULTS.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax
from flax import struct
from mujoco import mjx

from mjx_reach import render
from mjx_reach.env import ARM_JOINTS, EnvConfig, load_model, posed_data

NUM_CLASSES = 3
"""0 background, 1 head, 2 ball."""
CLASS_NAMES = ("background", "head", "ball")
HEAD_GEOMS = ("head", "finger_left", "finger_right")
BALL_GEOM = "ball"
CAMERA = "front"
MAX_OBJECTS = 2
"""Ground-truth slots per frame: slot 0 the head, slot 1 the ball (each with a validity flag)."""


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """Detector, default boxes, loss, inference and data settings. Frozen: a static argument."""

    image_size: int = 64
    """Height and width of the front-camera frame."""
    width_mult: float = 1.0
    """MobileNet width multiplier alpha: every layer has `max(8, round(alpha * c))` channels."""
    channels: tuple[int, int, int, int] = (16, 32, 64, 128)
    """Channels of the stem (stride 2) and of the stride-2, -4 and -8 stages at alpha = 1."""
    blocks: tuple[int, int, int] = (2, 2, 2)
    """Depthwise-separable blocks in the stride-2, -4 and -8 stages (the first of the stride-4
    and -8 stages downsamples)."""
    anchor_sizes: tuple[tuple[float, ...], ...] = ((3.0, 5.0), (7.0, 11.0), (15.0, 24.0))
    """Square default-box sides (px) per feature map (stride 2, 4, 8)."""
    aspect_ratios: tuple[float, ...] = (2.0, 0.5)
    """Extra width/height ratios, added to the first size of every feature map."""
    iou_threshold: float = 0.5
    """A default box with IoU >= this with an object is matched to it."""
    neg_pos_ratio: float = 3.0
    """Hard negative mining: negatives kept per positive."""
    min_negatives: int = 8
    """Negatives kept in a frame without any object."""
    variances: tuple[float, float] = (0.1, 0.2)
    """SSD's encoding variances of the centre and the size offsets."""
    loc_weight: float = 1.0
    """alpha of SSD's loss: weight of the localisation term."""
    learning_rate: float = 1e-3
    """Adam step size (the peak of the schedule)."""
    decay_steps: int = 0
    """Cosine decay of the step size to 1% over this many steps after a 2% warm-up; 0 keeps it
    constant (the CLI sets it to --steps)."""
    grad_clip: float = 10.0
    """Gradients are clipped to this global norm."""
    background_prior: float = 0.99
    """Initial background probability of every default box (the class bias init), so the
    first steps are not spent unlearning a uniform softmax over ~5000 mostly-empty boxes."""
    weight_decay: float = 0.0
    """Decoupled weight decay (AdamW) when > 0."""
    score_threshold: float = 0.5
    """A class counts as found when its best box scores at least this."""
    nms_iou: float = 0.45
    """Greedy NMS drops boxes overlapping a better one of the same class by more than this."""
    nms_top_k: int = 32
    """Boxes per class entering NMS (the best-scoring ones)."""
    max_detections: int = 4
    """Boxes per class kept after NMS."""
    min_pixels: int = 2
    """An object with fewer visible pixels is not labelled (valid = 0)."""
    joint_noise: tuple[float, ...] = (1.2, 0.7, 0.9, 1.2, 1.2, 3.1416)
    """Half-widths (rad) of the uniform joint noise around `home_qpos` in generated frames."""
    target_margin: float = 0.05
    """Balls are sampled in the env's target box grown by this (m) on every side."""
    near_head_fraction: float = 0.25
    """Fraction of frames whose ball is placed within `near_head_radius` of the tip instead, so
    the data holds the close and occluded views a reaching policy produces."""
    near_head_radius: float = 0.06
    """Radius (m) of the ball offsets around the tip in those frames."""
    colour_jitter: float = 0.08
    """Relative uniform jitter of every geom colour and of the light (0 renders the nominal
    scene)."""

    def __post_init__(self) -> None:
        if self.image_size % 8:
            raise ValueError(f"image_size must be a multiple of 8, got {self.image_size}")
        if len(self.anchor_sizes) != len(FEATURE_STRIDES):
            raise ValueError(f"anchor_sizes needs {len(FEATURE_STRIDES)} tuples (one per map)")
        if self.width_mult <= 0:
            raise ValueError(f"width_mult must be > 0, got {self.width_mult}")
        if len(self.joint_noise) != len(ARM_JOINTS):
            raise ValueError(f"joint_noise needs {len(ARM_JOINTS)} values")


FEATURE_STRIDES = (2, 4, 8)
"""Strides of the feature maps the predictors read (32x32, 16x16, 8x8 for 64x64 frames)."""
_DEFAULT_CFG = DetectorConfig()
_DEFAULT_ENV = EnvConfig()


# ---- default boxes, IoU, encoding ---------------------------------------------------------------


def anchors_per_cell(cfg: DetectorConfig, level: int) -> int:
    return len(cfg.anchor_sizes[level]) + len(cfg.aspect_ratios)


def default_boxes(cfg: DetectorConfig) -> np.ndarray:
    """SSD default boxes, (P, 4) float32 `(cx, cy, w, h)` in [0, 1] image coordinates.

    Ordered map by map (stride 2, 4, 8), then row, column, then box of the cell, the order in
    which `SSDLite` flattens its predictions.
    """
    s = cfg.image_size
    out = []
    for level, stride in enumerate(FEATURE_STRIDES):
        n = s // stride
        sizes = cfg.anchor_sizes[level]
        shapes = [(a / s, a / s) for a in sizes]
        for r in cfg.aspect_ratios:
            shapes.append((sizes[0] * math.sqrt(r) / s, sizes[0] / math.sqrt(r) / s))
        centre = (np.arange(n) + 0.5) / n
        cy, cx = np.meshgrid(centre, centre, indexing="ij")  # (n, n)
        for i in range(n):
            for j in range(n):
                for w, h in shapes:
                    out.append((cx[i, j], cy[i, j], w, h))
    return np.asarray(out, np.float32)


def center_to_corners(b: jax.Array) -> jax.Array:
    """`(..., 4)` `(cx, cy, w, h)` -> `(x0, y0, x1, y1)`."""
    c, wh = b[..., :2], b[..., 2:]
    return jnp.concatenate([c - wh / 2, c + wh / 2], axis=-1)


def corners_to_center(b: jax.Array) -> jax.Array:
    """`(..., 4)` `(x0, y0, x1, y1)` -> `(cx, cy, w, h)`."""
    return jnp.concatenate([(b[..., :2] + b[..., 2:]) / 2, b[..., 2:] - b[..., :2]], axis=-1)


def iou(a: jax.Array, b: jax.Array) -> jax.Array:
    """IoU of corner boxes `a (N, 4)` and `b (M, 4)` -> `(N, M)`; 0 where the union is empty."""
    lo = jnp.maximum(a[:, None, :2], b[None, :, :2])
    hi = jnp.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = jnp.prod(jnp.clip(hi - lo, 0.0), axis=-1)
    area_a = jnp.prod(jnp.clip(a[:, 2:] - a[:, :2], 0.0), axis=-1)
    area_b = jnp.prod(jnp.clip(b[:, 2:] - b[:, :2], 0.0), axis=-1)
    union = area_a[:, None] + area_b[None, :] - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)


def encode(boxes: jax.Array, priors: jax.Array, variances: Sequence[float]) -> jax.Array:
    """SSD offsets of corner `boxes (P, 4)` w.r.t. centre-form `priors (P, 4)` -> `(P, 4)`."""
    c = corners_to_center(boxes)
    d_c = (c[:, :2] - priors[:, :2]) / (variances[0] * priors[:, 2:])
    d_s = jnp.log(jnp.maximum(c[:, 2:], 1e-6) / priors[:, 2:]) / variances[1]
    return jnp.concatenate([d_c, d_s], axis=-1)


def decode(offsets: jax.Array, priors: jax.Array, variances: Sequence[float]) -> jax.Array:
    """Corner boxes `(P, 4)` of SSD `offsets (P, 4)` w.r.t. centre-form `priors (P, 4)`."""
    c = priors[:, :2] + offsets[:, :2] * variances[0] * priors[:, 2:]
    # Clipped so an untrained net's exp cannot overflow.
    s = priors[:, 2:] * jnp.exp(jnp.clip(offsets[:, 2:] * variances[1], -10.0, 4.0))
    return center_to_corners(jnp.concatenate([c, s], axis=-1))


def match(
    gt_boxes: jax.Array,
    gt_labels: jax.Array,
    gt_valid: jax.Array,
    priors: jax.Array,
    iou_threshold: float,
    variances: Sequence[float],
) -> tuple[jax.Array, jax.Array]:
    """SSD matching of one frame's objects to the default boxes.

    Every default box takes the object it overlaps most if that IoU is >= `iou_threshold`; every
    valid object also takes its best default box whatever the IoU (a 3 px ball may overlap no
    default box by 0.5), overriding the threshold rule.

    Args:
      gt_boxes: (M, 4) corner boxes in [0, 1]; gt_labels: (M,) int32 classes >= 1;
      gt_valid: (M,) bool/float, invalid slots are ignored; priors: (P, 4) centre-form.

    Returns:
      labels (P,) int32, 0 for background; offsets (P, 4) float32 encoded targets (meaningful
      where labels > 0).
    """
    valid = gt_valid > 0
    overlaps = jnp.where(valid[None, :], iou(center_to_corners(priors), gt_boxes), -1.0)  # (P, M)
    best_gt = jnp.argmax(overlaps, axis=1)  # (P,)
    best_gt_iou = jnp.max(overlaps, axis=1)
    best_prior = jnp.argmax(overlaps, axis=0)  # (M,)
    # Force each valid object's best prior onto it; an invalid slot writes to an index past the
    # end, which the scatter drops.
    num_priors = priors.shape[0]
    forced = jnp.where(valid, best_prior, num_priors)
    obj = jnp.arange(gt_boxes.shape[0])
    best_gt = best_gt.at[forced].set(obj, mode="drop")
    best_gt_iou = best_gt_iou.at[forced].set(2.0, mode="drop")
    positive = best_gt_iou >= iou_threshold
    labels = jnp.where(positive, gt_labels[best_gt], 0).astype(jnp.int32)
    offsets = encode(gt_boxes[best_gt], priors, variances)
    return labels, jnp.where(positive[:, None], offsets, 0.0)


# ---- network ------------------------------------------------------------------------------------


def _channels(cfg: DetectorConfig, c: int) -> int:
    return max(8, int(round(cfg.width_mult * c)))


class DepthwiseConv3x3(nn.Module):
    """Depthwise 3x3 convolution (padding 1) as nine shifted multiply-adds.

    The same map as `nn.Conv(C, (3, 3), feature_group_count=C)`, written as elementwise ops,
    which XLA fuses into one loop: its grouped convolution is ~50x slower on CPU for these
    sizes, and this form is as fast on GPU.
    """

    stride: int = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        kernel = self.param(
            "kernel", nn.initializers.he_normal(in_axis=(0, 1), out_axis=()), (3, 3, c)
        )
        bias = self.param("bias", nn.initializers.zeros, (c,))
        s = self.stride
        ho, wo = (h + s - 1) // s, (w + s - 1) // s
        xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
        out = bias
        for i in range(3):
            for j in range(3):
                end = (b, i + (ho - 1) * s + 1, j + (wo - 1) * s + 1, c)
                out = out + jax.lax.slice(xp, (0, i, j, 0), end, (1, s, s, 1)) * kernel[i, j]
        return out


class SeparableConv(nn.Module):
    """Depthwise 3x3 (stride `stride`) then pointwise 1x1, each with ReLU6 (MobileNetV1)."""

    features: int
    stride: int = 1
    activate_final: bool = True
    bias_init: Callable = nn.initializers.zeros

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.relu6(DepthwiseConv3x3(self.stride, name="depthwise")(x))
        x = nn.Dense(
            self.features,
            kernel_init=nn.initializers.he_normal(),
            bias_init=self.bias_init,
            name="pointwise",
        )(x)
        return nn.relu6(x) if self.activate_final else x


class SSDLite(nn.Module):
    """MobileNet-SSD-lite. `(B, H, W, 3) uint8` -> class logits `(B, P, 3)`, offsets `(B, P, 4)`."""

    cfg: DetectorConfig

    @nn.compact
    def __call__(self, images: jax.Array) -> tuple[jax.Array, jax.Array]:
        cfg = self.cfg
        x = images.astype(jnp.float32) / 255.0 - 0.5
        x = nn.Conv(
            _channels(cfg, cfg.channels[0]),
            (3, 3),
            strides=2,
            padding="SAME",
            kernel_init=nn.initializers.he_normal(),
            name="stem",
        )(x)
        x = nn.relu6(x)
        # Class bias: background at `background_prior`, the rest shared equally.
        p = cfg.background_prior
        logit0 = math.log(p / ((1 - p) / (NUM_CLASSES - 1)))
        bias0 = np.zeros(NUM_CLASSES, np.float32)
        bias0[0] = logit0

        def bias_init(key, shape, dtype=jnp.float32):
            return jnp.tile(jnp.asarray(bias0, dtype), shape[0] // NUM_CLASSES)

        features = []
        for stage, (c, n) in enumerate(zip(cfg.channels[1:], cfg.blocks, strict=True)):
            for b in range(n):
                stride = 2 if (stage > 0 and b == 0) else 1
                x = SeparableConv(_channels(cfg, c), stride, name=f"stage{stage}_block{b}")(x)
            features.append(x)
        logits, offsets = [], []
        for level, f in enumerate(features):
            a = anchors_per_cell(cfg, level)
            batch = f.shape[0]
            cls = SeparableConv(
                a * NUM_CLASSES, activate_final=False, bias_init=bias_init, name=f"cls{level}"
            )(f)
            loc = SeparableConv(a * 4, activate_final=False, name=f"loc{level}")(f)
            logits.append(cls.reshape(batch, -1, NUM_CLASSES))
            offsets.append(loc.reshape(batch, -1, 4))
        return jnp.concatenate(logits, axis=1), jnp.concatenate(offsets, axis=1)


def init_params(cfg: DetectorConfig, key: jax.Array) -> Any:
    """Fresh parameters of `SSDLite(cfg)`."""
    dummy = jnp.zeros((1, cfg.image_size, cfg.image_size, 3), jnp.uint8)
    return SSDLite(cfg).init(key, dummy)["params"]


# ---- loss and training --------------------------------------------------------------------------


@struct.dataclass
class Batch:
    """Generated frames with their labels (leading axis n).

    images: (n, H, W, 3) uint8 front-camera frames; boxes: (n, 2, 4) float32 corner boxes
    `(x0, y0, x1, y1)` in [0, 1] (slot 0 head, slot 1 ball); labels: (n, 2) int32 (1, 2);
    valid: (n, 2) float32, 1 where the object has >= `min_pixels` pixels; pixels: (n, 2)
    float32 visible pixels of each object; ball_uv: (n, 2) float32 pinhole projection of the
    ball centre in pixels `(u, v)` (pixel (r, c) spans [c, c + 1) x [r, r + 1)).
    """

    images: jax.Array
    boxes: jax.Array
    labels: jax.Array
    valid: jax.Array
    pixels: jax.Array
    ball_uv: jax.Array


@struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    step: jax.Array


def make_optimizer(cfg: DetectorConfig) -> optax.GradientTransformation:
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
    params = init_params(cfg, key)
    return TrainState(
        params=params,
        opt_state=make_optimizer(cfg).init(params),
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
    priors = jnp.asarray(default_boxes(cfg))
    labels, targets = jax.vmap(
        lambda b, lab, v: match(b, lab, v, priors, cfg.iou_threshold, cfg.variances)
    )(batch.boxes, batch.labels, batch.valid)  # (B, P), (B, P, 4)
    pos = labels > 0
    num_pos = jnp.sum(pos, axis=1)  # (B,)
    logp = jax.nn.log_softmax(logits, axis=-1)
    ce = -jnp.take_along_axis(logp, labels[..., None], axis=-1)[..., 0]  # (B, P)
    # Hard negatives: the background boxes the net is most wrong about, per frame.
    neg_score = jax.lax.stop_gradient(jnp.where(pos, -jnp.inf, ce))
    num_neg = jnp.maximum(cfg.neg_pos_ratio * num_pos, cfg.min_negatives).astype(jnp.int32)
    num_neg = jnp.minimum(num_neg, neg_score.shape[1] - num_pos)
    # The num_neg-th largest loss of each frame (one sort; ties may keep a few more).
    kth = jnp.take_along_axis(-jnp.sort(-neg_score, axis=1), num_neg[:, None] - 1, axis=1)
    neg = (neg_score >= kth) & ~pos & (num_neg[:, None] > 0)
    conf = jnp.sum(jnp.where(pos | neg, ce, 0.0))
    loc = jnp.sum(jnp.where(pos[..., None], optax.huber_loss(offsets, targets, delta=1.0), 0.0))
    n = jnp.maximum(jnp.sum(num_pos), 1).astype(jnp.float32)
    loss = (conf + cfg.loc_weight * loc) / n
    metrics = {
        "train/loss": loss,
        "train/conf_loss": conf / n,
        "train/loc_loss": loc / n,
        "train/matches_per_frame": jnp.mean(num_pos.astype(jnp.float32)),
    }
    return loss, metrics


def make_train_step(cfg: DetectorConfig) -> Callable[[TrainState, Batch], tuple[TrainState, dict]]:
    """Pure `train_step(state, batch) -> (state, metrics)`: one Adam step on the SSD loss."""
    model, opt = SSDLite(cfg), make_optimizer(cfg)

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


# ---- inference ----------------------------------------------------------------------------------


@struct.dataclass
class Detections:
    """Detections per class (head, ball) of one frame (or with a leading batch axis).

    boxes: (2, K, 4) corner boxes in [0, 1] after NMS, best first; scores: (2, K); valid: (2, K)
    bool, kept by NMS and scoring >= `score_threshold`; best_box: (2, 4), best_score: (2,),
    found: (2,) bool (the first of each class).
    """

    boxes: jax.Array
    scores: jax.Array
    valid: jax.Array
    best_box: jax.Array
    best_score: jax.Array
    found: jax.Array


def nms(
    boxes: jax.Array, scores: jax.Array, iou_threshold: float, top_k: int, max_out: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Greedy non-maximum suppression with static shapes.

    Args:
      boxes: (P, 4) corner boxes; scores: (P,) of one class.
      iou_threshold: a box overlapping a better kept box by more than this is dropped.
      top_k: the best `top_k` boxes enter NMS; max_out: boxes returned.

    Returns:
      boxes (max_out, 4), scores (max_out,) (0 where suppressed or padding) and kept (max_out,)
      bool, best first.
    """
    k = min(top_k, scores.shape[0])
    top_scores, idx = jax.lax.top_k(scores, k)
    top_boxes = boxes[idx]
    overlaps = iou(top_boxes, top_boxes)

    def body(i, keep):
        suppress = (overlaps[i] > iou_threshold) & (jnp.arange(k) > i) & keep[i]
        return keep & ~suppress

    keep = jax.lax.fori_loop(0, k, body, jnp.ones((k,), bool))
    kept_scores = jnp.where(keep, top_scores, -1.0)
    m = min(max_out, k)
    out_scores, order = jax.lax.top_k(kept_scores, m)
    out_boxes = top_boxes[order]
    kept = out_scores >= 0
    out_scores = jnp.maximum(out_scores, 0.0)
    if m < max_out:  # fewer candidates than outputs: pad
        pad = max_out - m
        out_boxes = jnp.pad(out_boxes, ((0, pad), (0, 0)))
        out_scores = jnp.pad(out_scores, (0, pad))
        kept = jnp.pad(kept, (0, pad))
    return out_boxes, out_scores, kept


def postprocess(cfg: DetectorConfig, logits: jax.Array, offsets: jax.Array) -> Detections:
    """Detections of one frame's raw predictions `logits (P, 3)`, `offsets (P, 4)`."""
    priors = jnp.asarray(default_boxes(cfg))
    boxes = jnp.clip(decode(offsets, priors, cfg.variances), 0.0, 1.0)
    probs = jax.nn.softmax(logits, axis=-1)
    per_class = [
        nms(boxes, probs[:, c], cfg.nms_iou, cfg.nms_top_k, cfg.max_detections)
        for c in range(1, NUM_CLASSES)
    ]
    out_boxes = jnp.stack([p[0] for p in per_class])  # (2, K, 4)
    out_scores = jnp.stack([p[1] for p in per_class])  # (2, K)
    kept = jnp.stack([p[2] for p in per_class])
    valid = kept & (out_scores >= cfg.score_threshold)
    return Detections(
        boxes=out_boxes,
        scores=out_scores,
        valid=valid,
        best_box=out_boxes[:, 0],
        best_score=out_scores[:, 0],
        found=valid[:, 0],
    )


def make_detect(cfg: DetectorConfig) -> Callable[[Any, jax.Array], Detections]:
    """Jitted `detect(params, images (B, H, W, 3) uint8) -> Detections` with a leading axis B."""
    model = SSDLite(cfg)

    def detect(params, images):
        logits, offsets = model.apply({"params": params}, images)
        return jax.vmap(lambda lg, of: postprocess(cfg, lg, of))(logits, offsets)

    return jax.jit(detect)


def box_centers_px(boxes: jax.Array, image_size: int) -> jax.Array:
    """Centres `(..., 2)` `(u, v)` in pixels of corner boxes `(..., 4)` in [0, 1]."""
    return (boxes[..., :2] + boxes[..., 2:]) / 2 * image_size


# ---- data from the simulator --------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Sim:
    """Static simulator handles of the data generator (built once per config)."""

    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    scene: render.Scene
    qpos_adr: np.ndarray
    mocap: int
    tip_site: int
    cam: int
    head_ids: tuple[int, ...]
    ball_id: int
    focal: float


@functools.lru_cache(maxsize=4)
def _sim(image_size: int) -> _Sim:
    m = load_model()
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
    # Concrete arrays even when first called inside a trace: they are cached across traces.
    with jax.ensure_compile_time_eval():
        mjx_model = mjx.put_model(m)
        scene = render.make_scene(m, image_size, image_size, (CAMERA,))
    return _Sim(
        mj_model=m,
        mjx_model=mjx_model,
        scene=scene,
        qpos_adr=np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS]),
        mocap=int(m.body_mocapid[m.body("target").id]),
        tip_site=m.site("tip").id,
        cam=cam,
        head_ids=tuple(m.geom(g).id for g in HEAD_GEOMS),
        ball_id=m.geom(BALL_GEOM).id,
        focal=(image_size / 2) / math.tan(math.radians(float(m.cam_fovy[cam])) / 2),
    )


def _posed(sim: _Sim, arm_qpos: jax.Array, ball_pos: jax.Array) -> mjx.Data:
    """Batched scenes at arm joint angles (n, 6) with the ball at (n, 3) (`env.posed_data`)."""
    qpos0 = jnp.asarray(sim.mj_model.qpos0, jnp.float32)
    return jax.vmap(
        lambda q, b: posed_data(sim.mjx_model, sim.mocap, qpos0.at[sim.qpos_adr].set(q), b)
    )(arm_qpos, ball_pos)


def boxes_from_segmentation(
    seg: jax.Array, class_ids: Sequence[Sequence[int]], min_pixels: int
) -> tuple[jax.Array, jax.Array]:
    """Ground-truth boxes of one frame from its geom-id segmentation.

    Args:
      seg: (H, W) int32 geom ids (-1 background); class_ids: per object slot, the geom ids that
        form it; min_pixels: fewer visible pixels make the slot invalid.

    Returns:
      boxes (M, 4) corner boxes in [0, 1]: the min/max pixel extents, pixel (r, c) spanning
      [c, c + 1) x [r, r + 1); valid (M,) float32; pixels (M,) float32 visible pixel counts.
    """
    h, w = seg.shape
    rows, cols = jnp.arange(h), jnp.arange(w)
    boxes, valid, pixels = [], [], []
    for ids in class_ids:
        mask = jnp.isin(seg, jnp.asarray(ids))
        in_col, in_row = jnp.any(mask, axis=0), jnp.any(mask, axis=1)
        x0 = jnp.min(jnp.where(in_col, cols, w))
        x1 = jnp.max(jnp.where(in_col, cols, -1)) + 1
        y0 = jnp.min(jnp.where(in_row, rows, h))
        y1 = jnp.max(jnp.where(in_row, rows, -1)) + 1
        count = jnp.sum(mask)
        ok = count >= min_pixels
        box = jnp.stack([x0 / w, y0 / h, x1 / w, y1 / h]).astype(jnp.float32)
        boxes.append(jnp.where(ok, box, 0.0))
        valid.append(ok.astype(jnp.float32))
        pixels.append(count.astype(jnp.float32))
    return jnp.stack(boxes), jnp.stack(valid), jnp.stack(pixels)


def render_batch(
    cfg: DetectorConfig, arm_qpos: jax.Array, ball_pos: jax.Array, key: jax.Array | None = None
) -> Batch:
    """Render and label front-camera frames of given arm poses and ball positions.

    Args:
      arm_qpos: (n, 6) joint angles; ball_pos: (n, 3) world ball centres.
      key: for the colour/light jitter (`cfg.colour_jitter`); None renders the nominal scene.

    Returns:
      Batch of n frames (jittable; n is the static leading size).
    """
    sim = _sim(cfg.image_size)
    n = arm_qpos.shape[0]
    data = _posed(sim, arm_qpos, ball_pos)
    scene = sim.scene
    if key is None or cfg.colour_jitter <= 0:
        jitter = jnp.ones((n, 3 + scene.colour.shape[0]), jnp.float32)
    else:
        j = cfg.colour_jitter
        jitter = jax.random.uniform(key, (n, 3 + scene.colour.shape[0]), minval=1 - j, maxval=1 + j)

    def draw(jit, d):
        s = scene.replace(
            ambient=scene.ambient * jit[0],
            diffuse=scene.diffuse * jit[1],
            colour=jnp.clip(scene.colour * jit[3:, None] * jit[2], 0.0, 1.0),
        )
        return render.render(s, d)

    frames = jax.vmap(draw)(jitter, data)
    seg = frames.seg[:, 0]  # (n, H, W)
    boxes, valid, pixels = jax.vmap(
        lambda s: boxes_from_segmentation(s, (sim.head_ids, (sim.ball_id,)), cfg.min_pixels)
    )(seg)
    # Pinhole projection of the ball centre (MuJoCo camera: looks along -z, y up).
    cam_pos, cam_mat = data.cam_xpos[:, sim.cam], data.cam_xmat[:, sim.cam]  # (n, 3), (n, 3, 3)
    p = jnp.einsum("nki,nk->ni", cam_mat, ball_pos - cam_pos)
    half = cfg.image_size / 2
    depth = jnp.maximum(-p[:, 2], 1e-6)
    ball_uv = jnp.stack(
        [half + sim.focal * p[:, 0] / depth, half - sim.focal * p[:, 1] / depth], axis=-1
    )
    labels = jnp.broadcast_to(jnp.asarray([1, 2], jnp.int32), (n, MAX_OBJECTS))
    return Batch(
        images=frames.rgb[:, 0],
        boxes=boxes,
        labels=labels,
        valid=valid,
        pixels=pixels,
        ball_uv=ball_uv,
    )


def sample_scene(
    key: jax.Array, n: int, cfg: DetectorConfig, env_cfg: EnvConfig = _DEFAULT_ENV
) -> tuple[jax.Array, jax.Array]:
    """Random arm poses (n, 6) (home pose + uniform `joint_noise`) and ball positions (n, 3)
    (uniform in the target box grown by `target_margin`, or near the tip for a fraction)."""
    sim = _sim(cfg.image_size)
    k_q, k_b, k_near, k_off = jax.random.split(key, 4)
    noise = jnp.asarray(cfg.joint_noise, jnp.float32)
    q = jnp.asarray(env_cfg.home_qpos, jnp.float32) + jax.random.uniform(
        k_q, (n, len(ARM_JOINTS)), minval=-noise, maxval=noise
    )
    lo = jnp.asarray(env_cfg.target_low, jnp.float32) - cfg.target_margin
    hi = jnp.asarray(env_cfg.target_high, jnp.float32) + cfg.target_margin
    ball = jax.random.uniform(k_b, (n, 3), minval=lo, maxval=hi)
    if cfg.near_head_fraction > 0:
        tip = _posed(sim, q, ball).site_xpos[:, sim.tip_site]
        off = jax.random.normal(k_off, (n, 3))
        off = off / jnp.linalg.norm(off, axis=-1, keepdims=True)
        off = off * cfg.near_head_radius * jax.random.uniform(k_near, (n, 1), minval=0.3)
        near = jax.random.uniform(jax.random.fold_in(k_near, 1), (n, 1)) < cfg.near_head_fraction
        ball = jnp.where(near, tip + off, ball)
    return q, ball


def make_dataset_batch(
    key: jax.Array, n: int, cfg: DetectorConfig = _DEFAULT_CFG, env_cfg: EnvConfig = _DEFAULT_ENV
) -> Batch:
    """`n` freshly simulated, rendered and labelled front-camera frames (jittable; `n`, `cfg`
    and `env_cfg` static)."""
    k_scene, k_jit = jax.random.split(key)
    q, ball = sample_scene(k_scene, n, cfg, env_cfg)
    return render_batch(cfg, q, ball, k_jit)


# ---- evaluation ---------------------------------------------------------------------------------


def average_precision(scores: np.ndarray, is_tp: np.ndarray, num_gt: int) -> float:
    """VOC all-point interpolated AP of detections `scores (D,)` flagged `is_tp (D,)`."""
    if num_gt == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    tp = np.cumsum(is_tp[order].astype(np.float64))
    fp = np.cumsum((~is_tp[order]).astype(np.float64))
    recall = tp / num_gt
    precision = tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    i = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


DIFFICULT_PIXELS = 4
"""Objects with fewer visible pixels (under a 2x2 patch: almost hidden, or at the frame's edge),
whose box one pixel of error already takes below IoU 0.5, are "difficult" in the sense of PASCAL
VOC: `evaluate_detections` also reports AP without them, and the share of such objects."""


def _class_ap(
    boxes: np.ndarray,
    scores: np.ndarray,
    kept: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray,
    scored: np.ndarray,
    iou_threshold: float,
) -> float:
    """AP of one class over frames: (N, K, 4) boxes, (N, K) scores and NMS-kept flags, (N, 4)
    labelled box, (N,) labelled and scored flags (a frame not scored adds no detection and no
    object)."""
    all_scores, all_tp = [], []
    for i in np.nonzero(scored)[0]:
        s, b = scores[i][kept[i]], boxes[i][kept[i]]
        tp = np.zeros(len(s), bool)
        if valid[i] and len(s):
            ov = np.asarray(iou(jnp.asarray(b), jnp.asarray(gt[i][None])))[:, 0]
            hits = np.nonzero(ov >= iou_threshold)[0]
            if len(hits):
                tp[hits[np.argmax(s[hits])]] = True
        all_scores.append(s)
        all_tp.append(tp)
    if not all_scores:
        return float("nan")
    return average_precision(
        np.concatenate(all_scores), np.concatenate(all_tp), int((valid & scored).sum())
    )


def evaluate_detections(
    det: Detections, batch: Batch, image_size: int, iou_threshold: float = 0.5
) -> dict[str, float]:
    """AP@`iou_threshold` per class and ball-centre errors of batched detections on `batch`.

    Every NMS-kept box of a class (any score) is a detection; a frame has at most one object
    per class, so a detection is a true positive when it overlaps it by >= `iou_threshold` and
    is the first (best-scoring) to do so. `ap50_<class>` counts every labelled object;
    `ap50_<class>_visible` sets aside the frames whose object is difficult (fewer than
    `DIFFICULT_PIXELS` visible pixels): neither the object nor that frame's detections of its
    class count, as VOC ignores its difficult objects. The ball-centre error is between the best
    ball box's centre and the labelled box's centre, over frames with a labelled ball that was
    found.
    """
    boxes, scores = np.asarray(det.boxes), np.asarray(det.scores)  # (N, 2, K, 4), (N, 2, K)
    kept = np.asarray(det.valid) | (scores > 0)
    gt, valid = np.asarray(batch.boxes), np.asarray(batch.valid) > 0  # (N, 2, 4), (N, 2)
    difficult = valid & (np.asarray(batch.pixels) < DIFFICULT_PIXELS)
    out: dict[str, float] = {}
    for c, name in enumerate(CLASS_NAMES[1:]):
        per_class = (boxes[:, c], scores[:, c], kept[:, c], gt[:, c], valid[:, c])
        everything = np.ones(len(valid), bool)
        out[f"eval/ap50_{name}"] = _class_ap(*per_class, everything, iou_threshold)
        out[f"eval/ap50_{name}_visible"] = _class_ap(*per_class, ~difficult[:, c], iou_threshold)
        out[f"eval/difficult_frac_{name}"] = float(difficult[:, c].mean())
        out[f"eval/found_rate_{name}"] = (
            float(np.mean(np.asarray(det.found)[valid[:, c], c]))
            if valid[:, c].any()
            else float("nan")
        )
        out[f"eval/false_found_{name}"] = (
            float(np.mean(np.asarray(det.found)[~valid[:, c], c]))
            if (~valid[:, c]).any()
            else float("nan")
        )
    sel = valid[:, 1] & np.asarray(det.found)[:, 1]
    err = np.linalg.norm(
        np.asarray(box_centers_px(det.best_box[:, 1], image_size))[sel]
        - np.asarray(box_centers_px(batch.boxes[:, 1], image_size))[sel],
        axis=-1,
    )
    out["eval/ball_center_err_median_px"] = float(np.median(err)) if len(err) else float("nan")
    # Over every labelled ball, found or not (the best box whatever its score).
    lab = valid[:, 1]
    err_all = np.linalg.norm(
        np.asarray(box_centers_px(det.best_box[:, 1], image_size))[lab]
        - np.asarray(box_centers_px(batch.boxes[:, 1], image_size))[lab],
        axis=-1,
    )
    out["eval/ball_center_err_median_px_all"] = (
        float(np.median(err_all)) if len(err_all) else float("nan")
    )
    out["eval/ball_center_err_p90_px"] = float(np.percentile(err, 90)) if len(err) else float("nan")
    out["eval/frames"] = float(boxes.shape[0])
    out["eval/ball_labelled_frac"] = float(valid[:, 1].mean())
    out["eval/head_labelled_frac"] = float(valid[:, 0].mean())
    return out


def evaluate(
    cfg: DetectorConfig,
    params: Any,
    key: jax.Array,
    num_frames: int = 512,
    chunk: int = 128,
) -> dict[str, float]:
    """AP@0.5 per class and ball-centre error (px) on `num_frames` held-out frames of the
    nominal scene (no colour jitter), generated from `key`."""
    eval_cfg = dataclasses.replace(cfg, colour_jitter=0.0)
    gen = jax.jit(make_dataset_batch, static_argnums=(1, 2))
    detect = make_detect(cfg)
    batches, dets = [], []
    chunk = min(chunk, num_frames)
    for i in range(max(1, math.ceil(num_frames / chunk))):
        b = gen(jax.random.fold_in(key, i), chunk, eval_cfg)
        batches.append(b)
        dets.append(detect(params, b.images))
    cat = functools.partial(jax.tree.map, lambda *xs: jnp.concatenate(xs)[:num_frames])
    return evaluate_detections(cat(*dets), cat(*batches), cfg.image_size)


# ---- checkpoints and CLI (the shell) ------------------------------------------------------------


TRAIN_HINT = "python -m mjx_reach.detector train --out DIR"


def config_from_dict(d: dict[str, Any]) -> DetectorConfig:
    """A `DetectorConfig` from its JSON dict (lists back to tuples)."""

    def tup(x):
        return tuple(tup(v) for v in x) if isinstance(x, list | tuple) else x

    fields = {f.name for f in dataclasses.fields(DetectorConfig)}
    return DetectorConfig(**{k: tup(v) for k, v in d.items() if k in fields})


def save_detector(
    directory: str | Path, cfg: DetectorConfig, params: Any, step: int = 0, **info: Any
) -> None:
    """Write `params` and `cfg` (and JSON-able `info`) as the detector checkpoint of `directory`,
    readable by `load_detector`. `directory` must not hold a checkpoint at `step` yet."""
    from mjx_reach import checkpoint

    config = {"detector": dataclasses.asdict(cfg), **info}
    with checkpoint.CheckpointSaver(checkpoint.checkpoint_dir(directory), max_to_keep=1) as saver:
        saver.save(step, {"params": params}, config)


def load_detector(directory: str | Path) -> tuple[DetectorConfig, Any]:
    """`(config, params)` of the detector trained into `directory` (the `--out` of `train`).

    Raises:
      CheckpointError: no detector checkpoint there (the message says how to train one).
    """
    from mjx_reach import checkpoint

    ckpt = checkpoint.checkpoint_dir(directory)
    try:
        raw = checkpoint.load_config(ckpt)
        cfg = config_from_dict(raw["detector"])
        abstract = {"params": jax.eval_shape(lambda: init_params(cfg, jax.random.key(0)))}
        state, _, _ = checkpoint.restore(ckpt, checkpoint.abstract_state(abstract))
    except (checkpoint.CheckpointError, KeyError, TypeError) as e:
        raise checkpoint.CheckpointError(
            f"No usable detector checkpoint in {Path(directory).absolute()} ({e}). Fix: train "
            f"one with `{TRAIN_HINT}` (DIR = {directory})."
        ) from e
    return cfg, state["params"]


def train(
    cfg: DetectorConfig,
    steps: int,
    batch_size: int,
    out: str | Path,
    overwrite: bool = False,
    seed: int = 0,
    chunk: int = 25,
    eval_frames: int = 512,
    progress: bool = True,
) -> dict[str, float]:
    """Train a detector for `steps` steps, checkpoint it into `out` and evaluate it."""
    from tqdm import tqdm

    from mjx_reach import checkpoint

    run_dir = checkpoint.prepare_run_dir(out, overwrite=overwrite)
    k_init, k_train, k_eval = _run_keys(seed)
    state = init_train_state(cfg, k_init)
    chunk = max(1, min(chunk, steps))
    step_chunk = make_train_chunk(cfg, batch_size, chunk)
    done, t0, metrics = 0, time.perf_counter(), {}
    with tqdm(total=steps, disable=not progress, desc="detector") as bar:
        while done < steps:
            n = min(chunk, steps - done)
            fn = step_chunk if n == chunk else make_train_chunk(cfg, batch_size, n)
            state, metrics = fn(state, jax.random.fold_in(k_train, done))
            metrics = {k: float(v) for k, v in metrics.items()}
            done += n
            bar.update(n)
            bar.set_postfix(loss=f"{metrics['train/loss']:.3f}")
    train_s = time.perf_counter() - t0
    save_detector(run_dir, cfg, state.params, steps, steps=steps, batch_size=batch_size)
    result = evaluate(cfg, state.params, k_eval, eval_frames)
    result.update(metrics)
    result["train/seconds"] = train_s
    result["train/frames_per_s"] = steps * batch_size / train_s
    (run_dir / "eval.json").write_text(json.dumps(result, indent=2))
    return result


def _run_keys(seed: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Init, training and held-out keys of a run of `seed` (`eval` reuses the held-out one)."""
    k_init, k_train, k_eval = jax.random.split(jax.random.key(seed), 3)
    return k_init, k_train, k_eval


def evaluate_saved(directory: str | Path, num_frames: int, seed: int = 0) -> dict[str, float]:
    """`evaluate` of the detector saved in `directory` on the held-out frames that `train` with
    `seed` reports on (so a run cut short before its report can still be scored)."""
    cfg, params = load_detector(directory)
    return evaluate(cfg, params, _run_keys(seed)[2], num_frames)


def _summary(result: dict[str, float]) -> str:
    return (
        f"AP@0.5 head {result['eval/ap50_head']:.3f}, ball {result['eval/ap50_ball']:.3f} "
        f"(without objects under {DIFFICULT_PIXELS} visible pixels: head "
        f"{result['eval/ap50_head_visible']:.3f}, ball {result['eval/ap50_ball_visible']:.3f}); "
        f"median ball-centre error {result['eval/ball_center_err_median_px']:.2f} px "
        f"on {int(result['eval/frames'])} held-out frames"
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mjx_reach.detector", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("train", help="train a detector on simulated frames and evaluate it")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--out", required=True, help="run directory (checkpoints/, eval.json)")
    p.add_argument("--overwrite", action="store_true", help="clear a previous run in --out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width-mult", type=float, default=DetectorConfig.width_mult)
    p.add_argument("--learning-rate", type=float, default=DetectorConfig.learning_rate)
    p.add_argument(
        "--lr-decay",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="cosine-decay the step size over --steps",
    )
    p.add_argument("--chunk", type=int, default=25, help="train steps per jitted call")
    p.add_argument("--eval-frames", type=int, default=1024)
    e = sub.add_parser("eval", help="score a saved detector on held-out frames")
    e.add_argument("--detector", required=True, help="the --out DIR of `train`")
    e.add_argument("--frames", type=int, default=1024)
    e.add_argument("--seed", type=int, default=0, help="the run's seed: the same held-out frames")
    e.add_argument("--save", action="store_true", help="write DIR/eval.json (never replaced)")
    args = parser.parse_args(argv)
    if args.command == "eval":
        return _eval_command(args)
    cfg = DetectorConfig(
        width_mult=args.width_mult,
        learning_rate=args.learning_rate,
        decay_steps=args.steps if args.lr_decay else 0,
    )
    result = train(
        cfg,
        args.steps,
        args.batch_size,
        args.out,
        overwrite=args.overwrite,
        seed=args.seed,
        chunk=args.chunk,
        eval_frames=args.eval_frames,
    )
    print(json.dumps(result, indent=2))
    print(_summary(result))
    return 0


def _eval_command(args: argparse.Namespace) -> int:
    from mjx_reach import checkpoint

    report = Path(args.detector) / "eval.json"
    if args.frames < 1:
        print(f"error: --frames must be >= 1, got {args.frames}", file=sys.stderr)
        return 2
    if args.save and report.exists():
        print(f"error: {report} exists; move it away to save a new report", file=sys.stderr)
        return 2
    try:
        result = evaluate_saved(args.detector, args.frames, args.seed)
    except checkpoint.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2))
    print(_summary(result))
    if args.save:
        report.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
