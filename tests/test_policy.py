"""The exported policy (`mjx_reach.export` -> `mjx_reach.policy`) against the JAX actor it came
from.

One recorded rollout of a rendering env wrapped by the boxes pipeline's `DetectorObsEnv` (32x32
frames, a 0.25-width detector whose score threshold is 0, so every reading is pushed) gives the
observations of every pipeline: joints, tip and ball for `state`, frames for `image` and `curl`,
and the detector's FIFO as the env computed it. Actors get every parameter perturbed from its init
(biases and LayerNorm offsets are zero there, and the mean layer is scaled by 1e-4), so a
parameter read wrongly shows, and actions are O(1). The CLI path (`train.py export`) is checked on
a saved tiny state run.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_cli import assert_user_error, cli

from mjx_reach import (
    checkpoint,
    curl,
    detector_obs,
    export,
    networks,
    policy,
    runs,
    sac,
    training,
)
from mjx_reach.detector.boxes import corners_to_center
from mjx_reach.detector.config import InferenceConfig, ModelConfig
from mjx_reach.detector.model import Detector, init_params, make_detect
from mjx_reach.detector_obs import HEAD, DetectorObsEnv
from mjx_reach.env import VELOCITY_LIMITS, EnvConfig, ReachEnv
from mjx_reach.pipelines import get_pipeline, make_image_encoder
from mjx_reach.vec_env import VecReachEnv

ROOT = Path(__file__).resolve().parents[1]
FAST_COMPILE = {"xla_backend_optimization_level": 0}
SIZE = 32
STEPS = 12  # two episodes of 8 steps: readings pushed at steps 0 and 5, then a new episode
ENV_CONFIG = EnvConfig(image_size=SIZE, episode_length=8, render=True)
DET_MODEL = ModelConfig(image_size=SIZE, width_mult=0.25)
DET_INFERENCE = InferenceConfig(score_threshold=0.0)
SAC_CONFIG = sac.SACConfig(actor_hidden=(16, 16), critic_hidden=(16,))
LIMITS = np.asarray(VELOCITY_LIMITS, np.float32)
NO_JAX = ("jax", "jaxlib", "flax", "optax", "orbax", "mujoco")


def _perturb(tree, seed: int):
    """Every leaf plus Gaussian noise (NumPy's: no compile): std 1/sqrt(fan-in) for kernels, 0.1
    for vectors."""
    rng = np.random.default_rng(seed)

    def noisy(x):
        std = 1.0 / np.sqrt(np.prod(x.shape[:-1])) if x.ndim > 1 else 0.1
        return jnp.asarray(x + std * rng.standard_normal(x.shape, np.float32))

    return jax.tree.map(noisy, jax.device_get(tree))


@pytest.fixture(scope="module")
def trained() -> Detector:
    init = jax.jit(init_params, static_argnums=0, compiler_options=FAST_COMPILE)
    params = init(DET_MODEL, jax.random.key(0))
    return Detector(DET_MODEL, _perturb(params, 1), DET_INFERENCE)


@pytest.fixture(scope="module")
def recorded(trained):
    """The rollout: every obs entry (T, ...) with T = STEPS + 1, `reset_step` (T,), and its env."""
    wrapped = DetectorObsEnv(VecReachEnv(ReachEnv(ENV_CONFIG), 1), "boxes", trained)

    def run(key):
        def body(state, k):
            nxt = wrapped.step(state, jax.random.uniform(k, (1, 6), minval=-1, maxval=1))
            return nxt, (nxt.obs, nxt.info["reset_step"])

        first = wrapped.reset(key)
        _, (obs, reset) = jax.lax.scan(body, first, jax.random.split(key, STEPS))
        cat = lambda a, b: jnp.concatenate([a, b[:, 0]])  # noqa: E731 (drop the env axis)
        return jax.tree.map(cat, first.obs, obs), cat(first.info["reset_step"], reset)

    obs, reset = jax.device_get(jax.jit(run, compiler_options=FAST_COMPILE)(jax.random.key(2)))
    return {k: np.asarray(v) for k, v in obs.items()}, np.asarray(reset) > 0, wrapped.env


_greedy = jax.jit(lambda agent, obs: sac.select_action(agent, obs, None, deterministic=True))


def _agent(obs: dict[str, np.ndarray], encoder, share_encoder: bool, layer_norm: bool = False):
    """A `SACState` holding a perturbed actor and nothing else `select_action` or the export
    would read (a whole `sac.init` compiles ~10x longer)."""
    cfg = dataclasses.replace(SAC_CONFIG, share_encoder=share_encoder, actor_layer_norm=layer_norm)
    actor, critic = sac.make_networks(6, cfg, encoder)
    params = jax.jit(actor.init, compiler_options=FAST_COMPILE)(jax.random.key(3), obs)["params"]
    return sac.SACState(
        actor_params=_perturb(params, 4),
        critic_params=None,
        target_critic_params=None,
        log_alpha=None,
        actor_opt_state=None,
        critic_opt_state=None,
        alpha_opt_state=None,
        step=None,
        config=cfg,
        actor=actor,
        critic=critic,
    )


def _reference(agent, obs: dict[str, np.ndarray], env: ReachEnv) -> np.ndarray:
    """The env's velocity command (rad/s) for the JAX actor's greedy actions, (T, 6)."""
    action = _greedy(agent, obs)
    return np.asarray(env._limit_velocity(jnp.asarray(obs["joints"]), action * LIMITS))


def _export(tmp_path: Path, agent, name: str, det: Detector | None = None) -> Path:
    meta, arrays = export.policy_arrays(agent, get_pipeline(name), ENV_CONFIG, det)
    return export.write(tmp_path / f"{name}.npz", meta, arrays)


def _act_state(pi: policy.Policy, obs: dict[str, np.ndarray]) -> np.ndarray:
    rows = zip(obs["joints"], obs["tip"], obs["target"], strict=True)
    return np.stack([pi.act(None, q, tip=t, target=g) for q, t, g in rows])


def _assert_actions_close(actual: np.ndarray, expected: np.ndarray) -> None:
    assert actual.dtype == np.float32 and actual.shape == expected.shape
    # In action units ([-1, 1] before the scaling to rad/s), as the JAX actor's.
    np.testing.assert_allclose(actual / LIMITS, expected / LIMITS, rtol=0, atol=1e-5)


def test_state_policy_matches_the_jax_actor_and_keeps_joint_ranges(tmp_path, recorded):
    obs, _, env = recorded
    # Two more rows at the joints' range ends: the command must not push past them.
    ends = np.stack([env.mj_model.jnt_range[:6, 1], env.mj_model.jnt_range[:6, 0]])
    obs = {
        "joints": np.concatenate([obs["joints"], ends.astype(np.float32)]),
        "tip": np.concatenate([obs["tip"], obs["tip"][:2]]),
        "target": np.concatenate([obs["target"], obs["target"][:2]]),
    }
    agent = _agent(obs, get_pipeline("state").make_encoder(), share_encoder=False)
    pi = policy.load(_export(tmp_path, agent, "state"))

    actual = _act_state(pi, obs)

    expected = _reference(agent, obs, env)
    _assert_actions_close(actual, expected)
    assert np.abs(expected[:-2]).max() > 0.5  # actions are O(1), not the init's ~1e-4
    # At the upper (lower) ends the actor asks to go further, and the command stops it.
    raw = np.asarray(_greedy(agent, obs))[-2:]
    assert (raw[0] > 0).any() and (raw[1] < 0).any()
    assert np.all(expected[-2] <= 0) and np.all(expected[-1] >= 0)
    with pytest.raises(ValueError, match="tip"):
        pi.act(None, obs["joints"][0])


@pytest.mark.parametrize(
    ("name", "encoder", "layer_norm"),
    [
        ("image", make_image_encoder, False),
        (
            "curl",
            lambda: curl.make_encoder(
                curl.CurlConfig(num_filters=4, latent_dim=8, compute_dtype="float32")
            ),
            True,
        ),
        # The default's bf16 learner: the policy acts in float32 (`sac.select_action`).
        ("curl", lambda: curl.make_encoder(curl.CurlConfig(num_filters=4, latent_dim=8)), False),
        (
            "curl",
            lambda: curl.make_encoder(curl.CurlConfig(num_filters=4, pad=0, crop_size=28)),
            False,
        ),
    ],
    ids=["image", "curl-layernorm-actor", "curl-bf16-learner", "curl-centre-crop"],
)
def test_pixel_policy_matches_the_jax_actor(tmp_path, recorded, name, encoder, layer_norm):
    obs, _, env = recorded
    obs = {k: obs[k] for k in ("joints", "pixels")}
    agent = _agent(obs, encoder(), share_encoder=True, layer_norm=layer_norm)
    pi = policy.load(_export(tmp_path, agent, name))

    actual = np.stack([pi.act(f, q) for f, q in zip(obs["pixels"], obs["joints"], strict=True)])

    _assert_actions_close(actual, _reference(agent, obs, env))
    with pytest.raises(ValueError, match="uint8"):
        pi.act(obs["pixels"][0].astype(np.float32), obs["joints"][0])


def test_numpy_detector_matches_the_jax_detector(tmp_path, recorded, trained):
    obs, _, _ = recorded
    front = obs["pixels"][:, 0]
    det = jax.jit(make_detect(DET_MODEL, DET_INFERENCE))(trained.params, front)
    expected = np.asarray(corners_to_center(det.best_box)[..., :2])  # (T, 2, 2)
    agent_obs = {"joints": obs["joints"], "ball_px": expected[:, 1]}
    agent = _agent(agent_obs, get_pipeline("pixel").make_encoder(), share_encoder=False)
    pi = policy.load(_export(tmp_path, agent, "pixel", trained))

    for image, centres, score in zip(front, expected, np.asarray(det.best_score), strict=True):
        found, actual = pi.detect(image)
        np.testing.assert_allclose(actual, centres, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(found, score >= DET_INFERENCE.score_threshold)
    assert len(np.unique(expected[:, 1, 0])) > 1  # the ball box moves with the frames


@pytest.mark.parametrize("mode", ["boxes", "pixel"])
def test_detector_policy_keeps_the_env_memory_and_matches_the_jax_actor(
    tmp_path, recorded, trained, mode
):
    obs, new_episode, env = recorded
    key = detector_obs.OBS_KEY[mode]
    if mode == "pixel":  # the ball at each episode's first frame, held (detector_obs's rule)
        det = jax.jit(make_detect(DET_MODEL, DET_INFERENCE))(trained.params, obs["pixels"][:, 0])
        ball = np.asarray(corners_to_center(det.best_box)[:, 1, :2])
        start = np.maximum.accumulate(np.where(new_episode, np.arange(len(ball)), 0))
        obs = {**obs, key: ball[start]}
    agent_obs = {"joints": obs["joints"], key: obs[key]}
    agent = _agent(agent_obs, get_pipeline(mode).make_encoder(), share_encoder=False)
    pi = policy.load(_export(tmp_path, agent, mode, trained))

    actual, memory = [], []
    for t in range(STEPS + 1):
        if new_episode[t]:
            pi.reset()
        actual.append(pi.act(obs["pixels"][t], obs["joints"][t]))
        memory.append(pi.memory.copy())

    np.testing.assert_allclose(np.stack(memory), obs[key], rtol=0, atol=1e-5)
    _assert_actions_close(np.stack(actual), _reference(agent, agent_obs, env))
    if mode == "boxes":  # readings of steps 0 and 5, then the new episode's first one
        assert new_episode.sum() == 2 and len(np.unique(obs[key][:, -1])) == 3


@pytest.mark.parametrize(("name", "mode"), [("boxes", "boxes"), ("boxes-offset", "offset")])
def test_boxes_memory_skips_misses_as_the_env_does(tmp_path, recorded, trained, name, mode):
    """Misses, scripted: nothing is pushed, and a first miss leaves zeros (`push_readings`); the
    boxes-offset memory holds the signed offsets (dx, dy) where boxes holds their norms."""
    obs, _, _ = recorded
    key = detector_obs.OBS_KEY[mode]
    width = detector_obs.obs_size(mode)
    agent_obs = {"joints": obs["joints"], key: np.zeros((len(obs["joints"]), width), np.float32)}
    agent = _agent(agent_obs, get_pipeline(name).make_encoder(), share_encoder=False)
    pi = policy.load(_export(tmp_path, agent, name, trained))
    assert pi.memory.shape == (width,)
    found = [False, True, False, True, True, False, True]  # at steps 0, 5, 10, ...
    history = jnp.zeros((1, width))
    for i, hit in enumerate(found):
        centres = np.asarray([[0.1 * i, 0.3], [0.2, 0.1]], np.float32)
        pi.detect = lambda image, c=centres, f=hit: (np.asarray([f, True]), c)
        for _ in range(detector_obs.DETECT_EVERY):
            pi.observe(obs["pixels"][0], obs["joints"][0])
        offset = jnp.asarray(centres[1:] - centres[HEAD])  # head to ball, (1, 2)
        reading = offset if mode == "offset" else jnp.linalg.norm(offset, axis=-1, keepdims=True)
        history = detector_obs.push_readings(
            history, reading, jnp.asarray([hit]), jnp.asarray([i == 0])
        )
        np.testing.assert_allclose(pi.memory, np.asarray(history[0]), rtol=0, atol=1e-7)
    assert pi.memory[-1] != 0 and pi.memory[0] == 0


def test_loading_and_acting_import_no_jax(tmp_path, recorded, trained):
    obs, _, _ = recorded
    agent_obs = {"joints": obs["joints"], "boxes": obs["boxes"]}
    agent = _agent(agent_obs, get_pipeline("boxes").make_encoder(), share_encoder=False)
    path = _export(tmp_path, agent, "boxes", trained)
    np.save(tmp_path / "frames.npy", obs["pixels"][0])
    script = (
        "import sys, numpy as np\n"
        "from mjx_reach import policy\n"
        f"pi = policy.load({str(path)!r})\n"
        f"v = pi.act(np.load({str(tmp_path / 'frames.npy')!r}), np.zeros(6, np.float32))\n"
        f"print(v.shape, sorted(m for m in sys.modules if m.split('.')[0] in {NO_JAX!r}))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "(6,) []"


# ---- the CLI ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory) -> tuple[Path, training.TrainState]:
    """A state run of 2 seeds saved at its init (one checkpoint, step 1), as `train.py` saves
    runs."""
    trainer = training.Trainer(
        training.TrainConfig(num_envs=2, steps_per_epoch=1, seed=5, seeds=2),
        EnvConfig(),
        SAC_CONFIG,
    )
    init = jax.jit(trainer.init_seeds, compiler_options=FAST_COMPILE)
    state = init(training.seed_keys(trainer.config))
    run = tmp_path_factory.mktemp("export") / "run"
    with checkpoint.CheckpointSaver(checkpoint.checkpoint_dir(run)) as saver:
        saver.save(1, state, runs.configs_to_json(trainer))
    return run, state


def test_export_command_writes_the_runs_policy(capsys, tmp_path, saved_run):
    run, state = saved_run
    out = tmp_path / "policy"  # no suffix added

    code, stdout, err = cli(capsys, "export", "--checkpoint", run, "--out", out)

    assert code == 0, err
    assert f"wrote {out}" in stdout and "state policy" in stdout
    pi = policy.load(out)
    assert pi.meta["source"]["step"] == 1 and pi.meta["run_config"]["train"]["pipeline"] == "state"
    # The first seed's agent by default, another with --seed-index; a seed the run lacks refused.
    code, _, err = cli(
        capsys, "export", "--checkpoint", run, "--out", tmp_path / "b", "--seed-index", "1"
    )
    assert code == 0, err
    for index, path in enumerate((out, tmp_path / "b")):
        pi = policy.load(path)
        assert pi.meta["source"]["seed"] == 5 + index
        one = training.select_seed(state, index)
        obs = {k: np.asarray(v) for k, v in one.env.obs.items() if k in networks.STATE_KEYS}
        expected = np.asarray(_greedy(one.agent, obs)) * LIMITS  # home pose: far from range ends
        _assert_actions_close(_act_state(pi, obs), expected)
    code, _, err = cli(
        capsys, "export", "--checkpoint", run, "--out", tmp_path / "c", "--seed-index", "2"
    )
    assert_user_error(code, err, "--seed-index 2", "0 to 1")


def test_export_refuses_an_existing_out_unless_overwrite(capsys, tmp_path, saved_run):
    run, _ = saved_run
    out = tmp_path / "policy.npz"
    out.write_bytes(b"keep me")

    code, _, err = cli(capsys, "export", "--checkpoint", run, "--out", out)

    assert_user_error(code, err, str(out), "--overwrite")
    assert err.count("\n") == 1 and out.read_bytes() == b"keep me"
    code, _, err = cli(capsys, "export", "--checkpoint", run, "--out", out, "--overwrite")
    assert code == 0, err
    assert policy.load(out).pipeline == "state"
    code, _, err = cli(capsys, "export", "--checkpoint", run, "--out", tmp_path, "--overwrite")
    assert_user_error(code, err, str(tmp_path), "folder")


def test_export_refuses_a_missing_checkpoint(capsys, tmp_path):
    missing, out = tmp_path / "nowhere", tmp_path / "policy.npz"

    code, _, err = cli(capsys, "export", "--checkpoint", missing, "--out", out)

    assert_user_error(code, err, str(missing), "does not exist")
    assert err.count("\n") == 1 and not out.exists()
