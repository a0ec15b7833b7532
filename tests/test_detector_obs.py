"""The detector pipelines (`boxes`, `boxes-offset`, `pixel`): the FIFO rule, observation shapes,
skipped misses, the true boxes of `--true-boxes`, and a tiny training run through `Trainer` with
a frozen (untrained) detector.

32x32 frames and a 0.25-width detector keep the CPU compiles small; what is checked is the
plumbing (shapes, when detections are pushed or held), not detection quality (test_detector.py).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_reach import detector_obs, export, randomize, runs, sac, training
from mjx_reach.detector.config import ModelConfig
from mjx_reach.detector.model import Detections, Detector, init_params
from mjx_reach.detector_obs import DETECT_EVERY, HISTORY, DetectorObsEnv
from mjx_reach.env import DETECTOR_CAMERA, EnvConfig, ReachEnv
from mjx_reach.vec_env import VecReachEnv

FAST_COMPILE = {"xla_backend_optimization_level": 0}
SIZE = 32
NUM_ENVS = 2
DET_CONFIG = ModelConfig(image_size=SIZE, width_mult=0.25)
ENV_CONFIG = EnvConfig(image_size=SIZE, episode_length=12, render=True)


@pytest.fixture(scope="module")
def untrained() -> Detector:
    """Fresh detector weights: every box scores ~0.005 for head and ball, so nothing is found."""
    return Detector(DET_CONFIG, init_params(DET_CONFIG, jax.random.key(0)))


def test_push_readings_skips_misses_and_restarts_episodes():
    history = jnp.asarray([[1.0, 2, 3, 4, 5]] * 4)
    distance = jnp.asarray([[9.0], [9.0], [7.0], [7.0]])
    push = jnp.asarray([True, False, True, False])
    new_episode = jnp.asarray([False, False, True, True])
    out = np.asarray(detector_obs.push_readings(history, distance, push, new_episode))
    np.testing.assert_array_equal(out[0], [2, 3, 4, 5, 9])  # pushed, newest last
    np.testing.assert_array_equal(out[1], [1, 2, 3, 4, 5])  # a miss pushes nothing
    np.testing.assert_array_equal(out[2], [7] * HISTORY)  # new episode: filled with the first
    np.testing.assert_array_equal(out[3], [0] * HISTORY)  # new episode, first detection missed
    # Readings of two values (the offsets) move as pairs.
    pairs = jnp.arange(2.0 * 2 * HISTORY).reshape(2, 2 * HISTORY)
    offset = jnp.asarray([[-1.0, 0.5], [0.25, -2.0]])
    out = np.asarray(
        detector_obs.push_readings(pairs, offset, jnp.asarray([True, True]), push[1:3])
    )
    np.testing.assert_array_equal(out[0], [*np.asarray(pairs[0, 2:]), -1.0, 0.5])
    np.testing.assert_array_equal(out[1], [0.25, -2.0] * HISTORY)
    # A per-env flag or a history of the wrong length is refused, not broadcast.
    with pytest.raises(AssertionError, match="shape"):
        detector_obs.push_readings(history, distance, push[:1], new_episode[:1])
    with pytest.raises(AssertionError, match="shape"):
        detector_obs.push_readings(history, jnp.zeros((4, 2)), push, new_episode)


class FakeDetect:
    """Stands in for `make_detect`: env 0 always finds both objects, env 1 never does; the boxes
    move with the frame (their centres follow its mean brightness), so pushes are visible."""

    def __call__(self, params, frames):
        e = frames.shape[0]
        level = jnp.mean(frames.astype(jnp.float32), axis=(1, 2, 3)) / 255.0  # (E,)
        head = jnp.stack([level, level, level + 0.1, level + 0.1], -1) * 0.5
        ball = jnp.full((e, 4), 0.4).at[:, 2:].set(0.5)
        best = jnp.stack([head, ball], axis=1)  # (E, 2, 4)
        found = jnp.broadcast_to((jnp.arange(e) == 0)[:, None], (e, 2))
        return Detections(
            boxes=best[:, :, None],
            scores=found[:, :, None].astype(jnp.float32),
            valid=found[:, :, None],
            best_box=best,
            best_score=found.astype(jnp.float32),
            found=found,
        )


def _rollout(wrapped: DetectorObsEnv, steps: int):
    """Observations and step counters of `steps` steps with constant actions, jitted once."""

    def run(key):
        def body(state, _):
            nxt = wrapped.step(state, jnp.full((wrapped.num_envs, 6), 0.7))
            return nxt, (nxt.obs[wrapped.key], nxt.info["step"], nxt.info["reset_step"])

        first = wrapped.reset(key)
        _, rows = jax.lax.scan(body, first, None, length=steps)
        return first.obs[wrapped.key], rows

    return jax.device_get(jax.jit(run, compiler_options=FAST_COMPILE)(jax.random.key(1)))


@pytest.fixture(scope="module")
def vec() -> VecReachEnv:
    return VecReachEnv(ReachEnv(ENV_CONFIG), NUM_ENVS)


def test_boxes_pushes_every_fifth_step_and_skips_missing_detections(vec, untrained):
    wrapped = DetectorObsEnv(vec, "boxes", untrained)
    wrapped._detect = FakeDetect()
    first, (obs, step, _) = _rollout(wrapped, 11)
    # The offset mode pushes on the same steps the signed offset whose norm is that distance.
    signed = DetectorObsEnv(vec, "offset", untrained)
    signed._detect = FakeDetect()
    first_offsets, (offsets, _, _) = _rollout(signed, 11)
    assert offsets.shape == (11, NUM_ENVS, 2 * HISTORY)
    for ours, theirs in ((first_offsets, first), (offsets, obs)):
        pairs = ours.reshape(*ours.shape[:-1], HISTORY, 2)
        np.testing.assert_allclose(np.linalg.norm(pairs, axis=-1), theirs, rtol=1e-6)
    # FakeDetect's ball centre (0.45, 0.45) lies down-right of its head's (0.5 * level + 0.025).
    assert np.all(offsets[-1, 0] > 0)
    assert first.shape == (NUM_ENVS, HISTORY) and obs.shape == (11, NUM_ENVS, HISTORY)
    np.testing.assert_array_equal(obs[:, 1], 0.0)  # env 1 never detects: nothing pushed
    assert np.all(first[0] == first[0, 0]) and first[0, 0] > 0  # filled with the first reading
    history = np.concatenate([first[None, 0], obs[:, 0]])  # env 0, steps 0..11
    steps = np.concatenate([[0], step[:, 0]])
    for t in range(1, len(steps)):
        if steps[t] % DETECT_EVERY == 0:  # pushed: shifted by one, new value last
            np.testing.assert_array_equal(history[t, :-1], history[t - 1, 1:])
        else:
            np.testing.assert_array_equal(history[t], history[t - 1])
    assert len(np.unique(history[:, -1])) == 3  # the readings of steps 0, 5 and 10


def test_pixel_holds_the_first_frames_ball_for_the_episode(vec, untrained):
    wrapped = DetectorObsEnv(vec, "pixel", untrained)
    first, (obs, _, reset_step) = _rollout(wrapped, 16)  # past the 12-step episode
    assert first.shape == (NUM_ENVS, 2) and np.all((first >= 0) & (first <= 1))
    assert not reset_step[:12].any() and reset_step[12].all()  # the second episode starts
    np.testing.assert_array_equal(obs[:12], np.broadcast_to(first, (12, NUM_ENVS, 2)))
    np.testing.assert_array_equal(obs[12:], np.broadcast_to(obs[12], (4, NUM_ENVS, 2)))


def test_wrapper_checks_its_inputs(untrained):
    no_render = VecReachEnv(ReachEnv(dataclasses.replace(ENV_CONFIG, render=False)), 2)
    with pytest.raises(ValueError, match="render"):
        DetectorObsEnv(no_render, "boxes", untrained)
    other_size = VecReachEnv(ReachEnv(dataclasses.replace(ENV_CONFIG, image_size=16)), 2)
    with pytest.raises(ValueError, match="32px"):
        DetectorObsEnv(other_size, "pixel", untrained)


def test_true_boxes_need_no_detector_and_find_the_ball_where_it_projects():
    """The true boxes (the segmentation's) from an env that renders nothing itself: the ball's
    box centre is the pinhole projection of its centre, to within the pixel grid."""
    no_render = VecReachEnv(ReachEnv(dataclasses.replace(ENV_CONFIG, render=False)), 8)
    wrapped = DetectorObsEnv(no_render, "pixel", None)
    state = jax.device_get(jax.jit(wrapped.reset)(jax.random.key(3)))
    assert "pixels" not in state.obs
    m = no_render.env.mj_model
    cam = m.camera(DETECTOR_CAMERA).id
    rel = np.einsum(
        "eki,ek->ei",
        state.data.cam_xmat[:, cam],
        state.info["target_pos"] - state.data.cam_xpos[:, cam],
    )  # the ball in the camera frame (looking along -z, y up)
    focal = 0.5 / np.tan(np.radians(m.cam_fovy[cam]) / 2)  # in image widths
    projected = 0.5 + focal * np.stack([rel[:, 0], -rel[:, 1]], axis=-1) / -rel[:, 2:]
    seen = np.any(state.obs["ball_px"] != 0, axis=-1)
    assert seen.sum() >= 4, "too few balls in view to check"
    np.testing.assert_allclose(state.obs["ball_px"][seen], projected[seen], rtol=0, atol=1 / SIZE)


def test_true_boxes_replace_the_detector_and_the_frames_in_a_run(tmp_path):
    with pytest.raises(ValueError, match="detector pipeline"):
        training.TrainConfig(true_boxes=True)
    config = training.TrainConfig(
        pipeline="boxes-offset", true_boxes=True, num_envs=NUM_ENVS, demos=2
    )
    trainer = training.Trainer(config, ENV_CONFIG, SAC_CONFIG)  # no detector
    assert not trainer.make_env().config.render and runs.load_detector(config) is None
    shapes = jax.eval_shape(trainer.init, jax.random.key(0))  # with its demo phase; no compile
    stored = shapes.buffer.data["obs"]
    assert set(stored) == {"joints", "offsets"}
    assert stored["offsets"].shape[1:] == (NUM_ENVS, 2 * HISTORY)
    # A video of such a run asks for the frames the run itself never draws.
    video = jax.eval_shape(trainer.make_vec(1, render=True).reset, jax.random.key(0)).obs
    assert video["pixels"].shape[0] == 1 and video["offsets"].shape == (1, 2 * HISTORY)
    # A real arm has no segmentation: such a run is not exported.
    with pytest.raises(ValueError, match="true boxes"):
        export.export_run(tmp_path / "policy.npz", trainer, tmp_path, {})
    randomized = dataclasses.replace(ENV_CONFIG, randomize=randomize.PRESETS["default"])
    with pytest.raises(ValueError, match="randomize"):
        training.Trainer(config, randomized, SAC_CONFIG)


def test_a_detector_run_can_give_its_critic_the_true_state():
    """`--asymmetric-critic` on a detector pipeline: the critic reads the joints, tip and ball
    positions, the actor the joints and the ball's pixel alone (what `export` writes)."""
    config = training.TrainConfig(
        pipeline="pixel", true_boxes=True, num_envs=NUM_ENVS, asymmetric_critic=True
    )
    trainer = training.Trainer(config, ENV_CONFIG, SAC_CONFIG)
    assert trainer.obs_keys == ("joints", "ball_px", "tip", "target")
    fresh = jax.eval_shape(trainer.init, jax.random.key(0))
    # Dense inputs: the actor's 6 joints + 2 pixel coordinates; each critic head's 6 joints, the
    # tip and ball positions (3 each) and the 6 actions.
    actor_in = jax.tree.leaves(fresh.agent.actor_params)
    critic_in = jax.tree.leaves(fresh.agent.critic_params)
    assert {leaf.shape[-2] for leaf in actor_in if leaf.ndim == 2} >= {8}
    assert {leaf.shape[-2] for leaf in critic_in if leaf.ndim == 3} >= {18}
    after, metrics = jax.eval_shape(trainer.make_epoch(), fresh)
    assert jax.tree.structure(after) == jax.tree.structure(fresh)
    assert "train/critic_loss" in metrics


def test_detector_pipelines_need_a_detector():
    with pytest.raises(ValueError, match="--detector DIR"):
        training.TrainConfig(pipeline="boxes")
    config = training.TrainConfig(pipeline="pixel", detector="/some/dir")
    with pytest.raises(ValueError, match="detector"):
        training.Trainer(config, ENV_CONFIG, sac.SACConfig())


SAC_CONFIG = sac.SACConfig(
    batch_size=8,
    updates_per_step=1,
    actor_hidden=(16,),
    critic_hidden=(16,),
    buffer_size=200,
    min_replay_size=8,
)


def test_tiny_boxes_run_with_demos(untrained):
    # One run (the boxes pipeline, the one with memory): the pixel pipeline differs only in the
    # wrapper's mode, checked above. About a minute of CPU compile.
    pipeline, width = "boxes", HISTORY
    config = training.TrainConfig(
        pipeline=pipeline, detector="unused", num_envs=NUM_ENVS, steps_per_epoch=7, demos=2
    )
    trainer = training.Trainer(config, ENV_CONFIG, SAC_CONFIG, detector=untrained)
    state = jax.jit(trainer.init)(jax.random.key(0))
    epoch = jax.jit(trainer.make_epoch(), compiler_options=FAST_COMPILE)
    assert trainer.demo_steps == 2 * 7  # a reset and 12 expert steps, the training envs' reset
    for _ in range(3):  # the demo phase, then an epoch that learns
        state, metrics = epoch(state)
    key = detector_obs.OBS_KEY[pipeline]
    stored = state.buffer.data["obs"]
    assert set(stored) == {"joints", key}  # no frames and no ball position in the buffer
    assert stored[key].shape[1:] == (NUM_ENVS, width)
    assert state.env.obs[key].shape == (NUM_ENVS, width)
    metrics = jax.device_get(metrics)
    assert metrics["train/updating"] > 0
    for name in ("train/critic_loss", "train/actor_loss"):
        assert np.isfinite(metrics[name]), name
