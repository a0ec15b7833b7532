"""How well a detector finds the head and the ball: PASCAL VOC's AP@0.5 per class and the
ball-centre error in pixels, on held-out simulated frames of the nominal scene."""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjx_reach.detector.boxes import box_centers_px, iou
from mjx_reach.detector.config import CLASS_NAMES, DetectorConfig
from mjx_reach.detector.data import Batch, make_dataset_batch
from mjx_reach.detector.model import Detections, make_detect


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
    eval_cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, colour_jitter=0.0))
    gen = jax.jit(make_dataset_batch, static_argnums=(1, 2))
    detect = make_detect(cfg.model, cfg.inference)
    batches, dets = [], []
    chunk = min(chunk, num_frames)
    for i in range(max(1, math.ceil(num_frames / chunk))):
        b = gen(jax.random.fold_in(key, i), chunk, eval_cfg)
        batches.append(b)
        dets.append(detect(params, b.images))
    cat = functools.partial(jax.tree.map, lambda *xs: jnp.concatenate(xs)[:num_frames])
    return evaluate_detections(cat(*dets), cat(*batches), cfg.model.image_size)
