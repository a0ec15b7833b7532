"""SSD's box maths (Liu et al. 2016): default boxes, IoU, offset encoding, matching, NMS.

Boxes are in [0, 1] image coordinates, as corners `(x0, y0, x1, y1)` or centres `(cx, cy, w, h)`.
Training matches default boxes to the ground truth by IoU (>= 0.5, plus the best default box of
every object even below 0.5, which the tiny ball needs) and encodes offsets with variances 0.1
(centre) / 0.2 (size); inference decodes them and runs a fixed-size greedy NMS per class, so every
shape is static and the detector jits and vmaps over envs. `boxes_from_segmentation` gives the
ground truth of a frame from its geom-id segmentation (the training labels, and the true boxes of
`TrainConfig.true_boxes`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_reach.detector.config import FEATURE_STRIDES, ModelConfig


def anchors_per_cell(cfg: ModelConfig, level: int) -> int:
    return len(cfg.anchor_sizes[level]) + len(cfg.aspect_ratios)


def default_boxes(cfg: ModelConfig) -> np.ndarray:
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


def box_centers_px(boxes: jax.Array, image_size: int) -> jax.Array:
    """Centres `(..., 2)` `(u, v)` in pixels of corner boxes `(..., 4)` in [0, 1]."""
    return (boxes[..., :2] + boxes[..., 2:]) / 2 * image_size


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
