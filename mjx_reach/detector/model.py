"""MobileNet-SSD-lite (Howard et al. 2017; MobileNetV2's SSDLite) and its inference.

A MobileNet backbone of depthwise-separable convolutions, with SSD-lite predictors (a depthwise
3x3 then a pointwise 1x1) on feature maps of stride 2, 4 and 8 (32x32, 16x16 and 8x8 for 64x64
frames), because the ball is only 3-5 px wide and the head 5-15 px. Classes: 0 background,
1 head, 2 ball. Inference decodes the offsets and runs NMS per class (`boxes.py`); `Detector` is
a trained detector as the env loop runs it (its model and inference settings, frozen params).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_reach.detector.boxes import anchors_per_cell, decode, default_boxes, nms
from mjx_reach.detector.config import NUM_CLASSES, InferenceConfig, ModelConfig

_DEFAULT_INFERENCE = InferenceConfig()


def _channels(cfg: ModelConfig, c: int) -> int:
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

    cfg: ModelConfig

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


def init_params(cfg: ModelConfig, key: jax.Array) -> Any:
    """Fresh parameters of `SSDLite(cfg)`."""
    dummy = jnp.zeros((1, cfg.image_size, cfg.image_size, 3), jnp.uint8)
    return SSDLite(cfg).init(key, dummy)["params"]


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


def postprocess(
    cfg: ModelConfig, inference: InferenceConfig, logits: jax.Array, offsets: jax.Array
) -> Detections:
    """Detections of one frame's raw predictions `logits (P, 3)`, `offsets (P, 4)`."""
    priors = jnp.asarray(default_boxes(cfg))
    boxes = jnp.clip(decode(offsets, priors, cfg.variances), 0.0, 1.0)
    probs = jax.nn.softmax(logits, axis=-1)
    per_class = [
        nms(boxes, probs[:, c], inference.nms_iou, inference.nms_top_k, inference.max_detections)
        for c in range(1, NUM_CLASSES)
    ]
    out_boxes = jnp.stack([p[0] for p in per_class])  # (2, K, 4)
    out_scores = jnp.stack([p[1] for p in per_class])  # (2, K)
    kept = jnp.stack([p[2] for p in per_class])
    valid = kept & (out_scores >= inference.score_threshold)
    return Detections(
        boxes=out_boxes,
        scores=out_scores,
        valid=valid,
        best_box=out_boxes[:, 0],
        best_score=out_scores[:, 0],
        found=valid[:, 0],
    )


def make_detect(
    cfg: ModelConfig, inference: InferenceConfig = _DEFAULT_INFERENCE
) -> Callable[[Any, jax.Array], Detections]:
    """Jitted `detect(params, images (B, H, W, 3) uint8) -> Detections` with a leading axis B."""
    model = SSDLite(cfg)

    def detect(params, images):
        logits, offsets = model.apply({"params": params}, images)
        return jax.vmap(lambda lg, of: postprocess(cfg, inference, lg, of))(logits, offsets)

    return jax.jit(detect)


@dataclasses.dataclass(frozen=True)
class Detector:
    """A trained detector as the env loop runs it: what its parameters were built for, how it
    is decoded, and the frozen parameters (`saved.load_detector` reads one, `save_detector`
    writes one)."""

    model: ModelConfig
    params: Any = dataclasses.field(compare=False, repr=False)
    inference: InferenceConfig = InferenceConfig()
