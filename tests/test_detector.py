"""Tests of the MobileNet-SSD-lite detector: box maths against hand-computed cases, NMS, labels
from the segmentation against the pinhole projection, overfitting one batch, checkpoints."""

import dataclasses
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_reach import checkpoint, run_dir
from mjx_reach.detector import __main__ as cli
from mjx_reach.detector import data
from mjx_reach.detector.boxes import (
    center_to_corners,
    decode,
    default_boxes,
    encode,
    iou,
    match,
    nms,
)
from mjx_reach.detector.config import DataConfig, DetectorConfig, FitConfig, ModelConfig
from mjx_reach.detector.data import Batch, make_dataset_batch
from mjx_reach.detector.fit import init_train_state, make_train_step
from mjx_reach.detector.metrics import average_precision, evaluate_detections
from mjx_reach.detector.model import Detections, Detector, init_params, make_detect
from mjx_reach.detector.saved import load_detector, save_detector, saved_config
from mjx_reach.env import EnvConfig

TINY = DetectorConfig(
    model=ModelConfig(width_mult=0.25),
    fit=FitConfig(learning_rate=5e-3),
    data=DataConfig(colour_jitter=0.0),
)
N = 8  # frames per generated batch, everywhere, so the renderer compiles once per function


def test_iou_hand_cases():
    a = jnp.asarray([[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 1.0, 1.0]])
    b = jnp.asarray([[1.0, 1.0, 3.0, 3.0], [0.0, 0.0, 2.0, 2.0], [5.0, 5.0, 6.0, 6.0]])
    expected = np.asarray([[1 / 7, 1.0, 0.0], [0.0, 0.25, 0.0]])
    np.testing.assert_allclose(np.asarray(iou(a, b)), expected, atol=1e-6)
    # Degenerate (zero-area) boxes give 0, not NaN.
    z = jnp.zeros((1, 4))
    assert float(iou(z, z)[0, 0]) == 0.0


def test_match_hand_case():
    # Priors (cx, cy, w, h): an exact copy of object 0, one shifted (IoU 7/9 with it), one far
    # away, and one best-but-poor prior for the tiny object 1 (IoU 0.25 < 0.5).
    priors = jnp.asarray(
        [
            [0.25, 0.25, 0.2, 0.2],
            [0.275, 0.25, 0.2, 0.2],
            [0.8, 0.2, 0.1, 0.1],
            [0.7, 0.7, 0.1, 0.1],
        ]
    )
    gt = jnp.asarray([[0.15, 0.15, 0.35, 0.35], [0.65, 0.65, 0.7, 0.7], [0.8, 0.15, 0.85, 0.25]])
    labels = jnp.asarray([1, 2, 1])
    valid = jnp.asarray([1.0, 1.0, 0.0])  # the third object is invalid: prior 2 stays background
    np.testing.assert_allclose(
        float(iou(center_to_corners(priors[1:2]), gt[:1])[0, 0]), 7 / 9, atol=1e-5
    )
    out_labels, offsets = match(gt, labels, valid, priors, 0.5, (0.1, 0.2))
    np.testing.assert_array_equal(np.asarray(out_labels), [1, 1, 0, 2])
    np.testing.assert_allclose(np.asarray(offsets[0]), 0.0, atol=1e-5)
    # Prior 1: centre 0.025 left of it over 0.1 * 0.2, same size.
    np.testing.assert_allclose(np.asarray(offsets[1]), [-1.25, 0.0, 0.0, 0.0], atol=1e-5)
    # Prior 3 (0.65..0.75) -> object 1 (0.65..0.7): centre -0.025 / (0.1 * 0.1), log(0.5) / 0.2.
    np.testing.assert_allclose(
        np.asarray(offsets[3]), [-2.5, -2.5, np.log(0.5) / 0.2, np.log(0.5) / 0.2], atol=1e-5
    )


def test_encode_decode_round_trip():
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    lo = jax.random.uniform(k1, (64, 2), maxval=0.8)
    boxes = jnp.concatenate(
        [lo, lo + jax.random.uniform(k2, (64, 2), minval=0.01, maxval=0.2)], axis=-1
    )
    priors = jnp.asarray(default_boxes(TINY.model))[jax.random.randint(k3, (64,), 0, 5000)]
    back = decode(encode(boxes, priors, (0.1, 0.2)), priors, (0.1, 0.2))
    np.testing.assert_allclose(np.asarray(back), np.asarray(boxes), atol=1e-5)


def test_default_boxes_layout():
    priors = default_boxes(ModelConfig())
    # 32x32, 16x16, 8x8 maps with 2 square sizes + 2 aspect ratios each.
    assert priors.shape == ((32 * 32 + 16 * 16 + 8 * 8) * 4, 4)
    np.testing.assert_allclose(priors[0], [1 / 64, 1 / 64, 3 / 64, 3 / 64], atol=1e-6)
    assert priors[:, :2].min() > 0 and priors[:, :2].max() < 1


def test_nms_keeps_best_of_overlapping_and_jits():
    boxes = jnp.asarray(
        [
            [0.1, 0.1, 0.3, 0.3],  # 0.8
            [0.11, 0.1, 0.31, 0.3],  # 0.9: best, overlaps box 0 by ~0.9
            [0.6, 0.6, 0.7, 0.7],  # 0.5: separate
            [0.6, 0.6, 0.7, 0.71],  # 0.3: overlaps box 2
            [0.0, 0.9, 0.05, 0.95],  # 0.1
        ]
    )
    scores = jnp.asarray([0.8, 0.9, 0.5, 0.3, 0.1])
    fn = jax.jit(lambda b, s: nms(b, s, 0.45, top_k=5, max_out=4))
    out_boxes, out_scores, kept = fn(boxes, scores)
    np.testing.assert_allclose(np.asarray(out_scores[:3]), [0.9, 0.5, 0.1], atol=1e-6)
    np.testing.assert_allclose(np.asarray(out_boxes[0]), np.asarray(boxes[1]))
    np.testing.assert_array_equal(np.asarray(kept), [True, True, True, False])
    # Fewer candidates than outputs: padded, static shapes.
    out_boxes, out_scores, kept = jax.jit(lambda b, s: nms(b, s, 0.45, 8, 8))(boxes, scores)
    assert out_boxes.shape == (8, 4) and kept.shape == (8,) and int(kept.sum()) == 3


def test_average_precision_voc_all_points():
    # Ranked: TP, FP, TP of 2 objects: precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1.
    ap = average_precision(np.asarray([0.9, 0.8, 0.7]), np.asarray([True, False, True]), 2)
    assert ap == pytest.approx(0.5 * 1.0 + 0.5 * (2 / 3))
    # A missed object caps recall: AP 0.5.
    assert average_precision(np.asarray([0.9]), np.asarray([True]), 2) == pytest.approx(0.5)


@pytest.fixture(scope="module")
def render_batch():
    return jax.jit(data.render_batch, static_argnums=0)


def test_labels_match_pinhole_projection(render_batch):
    # Home pose (head above the target box) and balls clear of the arm, plus one under the
    # floor (hidden) and one far to the side (out of view).
    home = jnp.broadcast_to(jnp.asarray(EnvConfig().home_qpos), (N, 6))
    balls = jnp.asarray(
        [
            [0.2, 0.2, 0.08],
            [0.2, -0.2, 0.08],
            [0.35, 0.2, 0.3],
            [0.35, -0.22, 0.25],
            [0.15, 0.0, 0.06],
            [0.4, 0.1, 0.1],
            [0.3, 0.0, -0.2],
            [0.3, 3.0, 0.2],
        ]
    )
    b = render_batch(TINY, home, balls)
    valid = np.asarray(b.valid)
    np.testing.assert_array_equal(valid[:, 0], 1.0)  # the head is always in view here
    np.testing.assert_array_equal(valid[:, 1], [1, 1, 1, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(np.asarray(b.boxes[6:, 1]), 0.0)
    px = np.asarray(b.boxes[:6, 1]) * TINY.model.image_size
    centre = (px[:, :2] + px[:, 2:]) / 2
    np.testing.assert_allclose(centre, np.asarray(b.ball_uv[:6]), atol=1.0)
    # Box size vs the projected diameter 2 f r / depth (within the 1-px quantisation).
    sim = data._sim(TINY.model.image_size)
    cam = sim.mj_model.cam_pos[sim.cam]
    depth = np.linalg.norm(np.asarray(balls[:6]) - cam, axis=-1)  # close to the planar depth
    diameter = 2 * sim.focal * 0.025 / depth
    np.testing.assert_allclose(px[:, 2] - px[:, 0], diameter, atol=1.5)
    assert b.images.shape == (N, 64, 64, 3) and b.images.dtype == jnp.uint8


def test_generated_batch_labels_are_consistent():
    gen = jax.jit(make_dataset_batch, static_argnums=(1, 2))
    b = gen(jax.random.key(0), N, TINY)
    valid, boxes = np.asarray(b.valid) > 0, np.asarray(b.boxes)
    assert valid.any()
    assert np.all(boxes[valid][:, 2:] > boxes[valid][:, :2])
    assert np.all(boxes[~valid] == 0.0)
    assert np.all((boxes >= 0) & (boxes <= 1))
    # The ball's box holds the projection of its centre, where the ball is in view.
    uv = np.asarray(b.ball_uv) / TINY.model.image_size
    ball = boxes[:, 1]
    sel = valid[:, 1]
    lo, hi = ball[sel, :2] - 1.5 / 64, ball[sel, 2:] + 1.5 / 64
    assert np.all((uv[sel] >= lo) & (uv[sel] <= hi))


@pytest.fixture(scope="module")
def overfit():
    """Train TINY for 150 steps on one batch of N frames, counting the step's traces."""
    gen = jax.jit(make_dataset_batch, static_argnums=(1, 2))
    batch = gen(jax.random.key(3), N, TINY)
    step = make_train_step(TINY)
    traces = []

    def counted(state, batch):
        traces.append(1)
        return step(state, batch)

    jitted = jax.jit(counted, donate_argnums=0)
    state = init_train_state(TINY, jax.random.key(0))
    losses = []
    for _ in range(150):
        state, metrics = jitted(state, batch)
        losses.append(metrics["train/loss"])
    return batch, state, np.asarray(losses), traces


def test_loss_decreases_and_overfits_one_batch(overfit):
    batch, state, losses, traces = overfit
    assert len(traces) == 1  # 150 calls, one trace
    assert np.all(np.isfinite(losses))
    assert losses[-1] < 0.3 * losses[0]
    det = make_detect(TINY.model, TINY.inference)(state.params, batch.images)
    result = evaluate_detections(det, batch, TINY.model.image_size)
    assert result["eval/ap50_head"] >= 0.9
    assert result["eval/ap50_ball"] >= 0.6
    assert result["eval/ball_center_err_median_px"] <= 1.0


def test_detect_shapes(overfit):
    batch, state, *_ = overfit
    det = make_detect(TINY.model, TINY.inference)(state.params, batch.images)
    k = TINY.inference.max_detections
    assert det.boxes.shape == (N, 2, k, 4) and det.scores.shape == (N, 2, k)
    assert det.best_box.shape == (N, 2, 4) and det.found.shape == (N, 2)
    assert det.found.dtype == jnp.bool_
    np.testing.assert_allclose(np.asarray(det.best_box), np.asarray(det.boxes[:, :, 0]))


def test_load_detector_missing_says_how_to_train(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="python -m mjx_reach.detector train"):
        load_detector(tmp_path / "nothing")


def test_checkpoint_round_trip(overfit, tmp_path):
    _, state, *_ = overfit
    out = tmp_path / "det"
    save_detector(out, Detector(TINY.model, state.params, TINY.inference), 150)
    loaded = load_detector(out)
    assert (loaded.model, loaded.inference) == (TINY.model, TINY.inference)
    chex.assert_trees_all_equal(loaded.params, state.params)


def test_cli_train_saves_and_reports(tmp_path, capsys):
    out = tmp_path / "cli"
    argv = ["train", "--steps", "2", "--batch-size", "4", "--out", str(out)]
    argv += ["--width-mult", "0.25", "--eval-frames", "4", "--chunk", "2"]
    assert cli.main(argv) == 0
    assert "AP@0.5 head" in capsys.readouterr().out
    result = json.loads((out / "eval.json").read_text())
    assert {"eval/ap50_head", "eval/ap50_ball", "eval/ball_center_err_median_px"} <= set(result)
    loaded = load_detector(out)
    assert loaded.model.width_mult == 0.25 and saved_config(out).fit.decay_steps == 2
    shapes = jax.eval_shape(lambda: init_params(loaded.model, jax.random.key(0)))
    assert jax.tree.structure(loaded.params) == jax.tree.structure(shapes)
    with pytest.raises(run_dir.RunDirError):  # no silent overwrite of a finished run
        cli.main(argv)

    # `eval` scores the saved detector on the same held-out frames as train's report.
    capsys.readouterr()
    assert cli.main(["eval", "--detector", str(out), "--frames", "4"]) == 0
    printed = capsys.readouterr().out
    rescored = json.loads(printed[: printed.rindex("}") + 1])
    for name, value in rescored.items():
        np.testing.assert_allclose(value, result[name], rtol=1e-5, err_msg=name)
    assert cli.main(["eval", "--detector", str(out), "--frames", "4", "--save"]) == 2
    assert "eval.json exists" in capsys.readouterr().err
    assert cli.main(["eval", "--detector", str(tmp_path / "none"), "--frames", "4"]) == 2
    assert "python -m mjx_reach.detector train" in capsys.readouterr().err


def test_ap_sets_aside_difficult_objects():
    """Three frames, one head each: two found exactly, one (2 visible pixels) missed by its only
    box, which scores highest. Every object counts in ap50_head; the difficult one and its box do
    not in _visible."""
    gt = np.array([[0.1, 0.1, 0.5, 0.5], [0.2, 0.2, 0.6, 0.6], [0.3, 0.3, 0.35, 0.35]])
    pred = gt.copy()
    pred[2] = [0.6, 0.6, 0.9, 0.9]  # no overlap with its object
    n = len(gt)
    scores = np.array([0.9, 0.9, 0.95])
    two = lambda a: np.stack([a, a], axis=1)  # noqa: E731  (head and ball slots alike)
    det = Detections(
        boxes=jnp.asarray(two(pred)[:, :, None]),
        scores=jnp.asarray(two(scores)[:, :, None]),
        valid=jnp.ones((n, 2, 1), bool),
        best_box=jnp.asarray(two(pred)),
        best_score=jnp.asarray(two(scores)),
        found=jnp.ones((n, 2), bool),
    )
    pixels = np.array([200.0, 200.0, 2.0])
    batch = Batch(
        images=jnp.zeros((n, 8, 8, 3), jnp.uint8),
        boxes=jnp.asarray(two(gt)),
        labels=jnp.tile(jnp.asarray([1, 2]), (n, 1)),
        valid=jnp.ones((n, 2)),
        pixels=jnp.asarray(two(pixels)),
        ball_uv=jnp.zeros((n, 2)),
    )
    result = evaluate_detections(det, batch, image_size=8)
    # Strict: the miss ranks first, so the precision is 2/3 at the highest recall, 2/3: AP 4/9.
    assert result["eval/ap50_head"] == pytest.approx(4 / 9)
    assert result["eval/ap50_head_visible"] == pytest.approx(1.0)
    assert result["eval/difficult_frac_head"] == pytest.approx(1 / 3)


def test_detector_saved_before_the_nested_config_still_loads(tmp_path):
    """Detectors saved with one flat dict of every field (before the config was nested) load
    with the same model and inference settings; a field no section knows is refused."""
    params = init_params(TINY.model, jax.random.key(0))
    flat = {}
    for part in (TINY.model, TINY.fit, TINY.inference, TINY.data):
        flat.update(json.loads(json.dumps(dataclasses.asdict(part))))
    with checkpoint.CheckpointSaver(checkpoint.checkpoint_dir(tmp_path / "old")) as saver:
        saver.save(0, {"params": params}, {"detector": flat, "steps": 1})
    with checkpoint.CheckpointSaver(checkpoint.checkpoint_dir(tmp_path / "odd")) as saver:
        saver.save(0, {"params": params}, {"detector": {**flat, "no_such_field": 1}})

    loaded = load_detector(tmp_path / "old")
    assert (loaded.model, loaded.inference) == (TINY.model, TINY.inference)
    assert saved_config(tmp_path / "old") == TINY
    with pytest.raises(checkpoint.CheckpointError, match="no_such_field"):
        load_detector(tmp_path / "odd")
