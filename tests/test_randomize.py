"""Tests of domain randomisation (`mjx_reach.randomize`): the draws (per env, per episode, the
same for the same key), the frames they give (each part changes only what it should, and nothing
with every part at its neutral value), the JAX and Pallas casters agreeing under it, the physics
left alone, and the saved format.

The frames are rendered on the model with the distractor, at poses set on the CPU by MuJoCo
(`mjx.put_data`, nothing to compile), by one jitted caster taking a full `render.Look`: every
look below fills the parts it does not vary with the scene's own values, so one compile serves
them all.
"""

import dataclasses
import json
import typing

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_reach import checkpoint, randomize, render, render_pallas
from mjx_reach.env import EnvConfig, ReachEnv, load_model
from mjx_reach.randomize import PRESETS, RandomizeConfig, Randomizer

SIZE = 64  # the ball spans ~10-40 pixels of the front camera
BOX = ((0.15, -0.25, 0.05), (0.40, 0.25, 0.35))
PRESET = PRESETS["distractor"]  # every part on
# Balls and distractors in view of the front camera, the arm near its home pose.
BALLS = ((0.25, 0.10, 0.15), (0.30, -0.15, 0.25), (0.20, 0.0, 0.10))
DISTRACTORS = ((0.30, -0.12, 0.12), (0.22, 0.15, 0.20), (0.35, 0.18, 0.30))
N = len(BALLS)
# `clean` and `looked` are two programs whose frames are compared bit for bit: both at XLA's
# default level, not the suite's level 0 (conftest), under which their float rounding differs.
XLA_O3 = {"xla_backend_optimization_level": 3}


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return load_model(distractor=True)


@pytest.fixture(scope="module")
def scene(model) -> render.Scene:
    return render.make_scene(model, SIZE, SIZE)


def _randomizer(model, scene, config: RandomizeConfig = PRESET) -> Randomizer:
    return Randomizer(config, model, scene, BOX)


@pytest.fixture(scope="module")
def states(model) -> mjx.Data:
    """N scenes (batched `mjx.Data`) posed by MuJoCo on the CPU."""
    d, out = mujoco.MjData(model), []
    ball, other = (model.body_mocapid[model.body(n).id] for n in ("target", "distractor"))
    for i in range(N):
        d.qpos[:] = np.asarray(EnvConfig().home_qpos) + 0.05 * np.sin(np.arange(6) + i)
        d.mocap_pos[ball], d.mocap_pos[other] = BALLS[i], DISTRACTORS[i]
        mujoco.mj_forward(model, d)
        out.append(mjx.put_data(model, d))
    return jax.tree.map(lambda *x: jnp.stack(x), *out)


@pytest.fixture(scope="module")
def keys() -> jax.Array:
    return jax.random.split(jax.random.key(7), N)


def _draw(randomizer: Randomizer, keys: jax.Array) -> randomize.Draws:
    return jax.device_get(jax.jit(jax.vmap(randomizer.draw))(keys))


@pytest.fixture(scope="module")
def draw(model, scene):
    """Jitted batched `Randomizer.draw` with every part on."""
    return jax.jit(jax.vmap(_randomizer(model, scene).draw))


@pytest.fixture(scope="module")
def draws(draw, keys) -> randomize.Draws:
    return jax.device_get(draw(keys))


@pytest.fixture(scope="module")
def clean(scene, states) -> render.Frames:
    render_clean = jax.jit(jax.vmap(lambda d: render.render(scene, d)), compiler_options=XLA_O3)
    return jax.device_get(render_clean(states))


@pytest.fixture(scope="module")
def looked(scene):
    """Jitted `(data, full look) -> Frames` of a batch, the JAX caster."""
    return jax.jit(jax.vmap(lambda d, look: render.render(scene, d, look)), compiler_options=XLA_O3)


def _full(scene: render.Scene, look: render.Look | None) -> render.Look:
    """`look` (batched) with the fields it leaves None at the scene's values."""
    given = {} if look is None else {k: v for k, v in vars(look).items() if v is not None}
    base = jax.tree.map(lambda x: np.broadcast_to(x, (N, *x.shape)), render.neutral_look(scene))
    return dataclasses.replace(base, **given)


def _render_part(model, scene, states, keys, looked, part: str) -> render.Frames:
    rand = _randomizer(model, scene, PRESET.only([part]))
    part_draws = _draw(rand, keys)
    data = jax.vmap(rand.view)(states, part_draws)
    return jax.device_get(looked(data, _full(scene, part_draws.look)))


# ---- configs ----------------------------------------------------------------------------------


def test_off_is_the_clean_env():
    rendered = ReachEnv(EnvConfig(render=True, image_size=8))
    assert rendered.randomizer is None and rendered.mj_model.ngeom == load_model().ngeom
    # Randomisation changes frames only: without them the env stays the clean one.
    unrendered = ReachEnv(EnvConfig(randomize=PRESET))
    assert unrendered.randomizer is None and unrendered.mj_model.ngeom == load_model().ngeom
    assert not RandomizeConfig().enabled and PRESET.enabled


def test_config_saved_and_old_configs_load():
    config = EnvConfig(randomize=PRESET.scaled(1.5))
    saved = json.loads(json.dumps(dataclasses.asdict(config)))
    assert checkpoint.config_from_json(EnvConfig, saved) == config
    del saved["randomize"]  # a run saved before randomisation existed
    assert checkpoint.config_from_json(EnvConfig, saved).randomize == RandomizeConfig()


def test_resolve_presets_scale_and_parts():
    assert set(typing.get_args(randomize.Preset)) == set(PRESETS)
    assert set(typing.get_args(randomize.Part)) == set(randomize.GROUPS)
    assert randomize.resolve("off") == RandomizeConfig()
    light = randomize.resolve("default", 1.5, ["light"])
    assert light == RandomizeConfig(
        light_angle=37.5, light_diffuse=0.3 * 1.5, light_ambient=0.3 * 1.5
    )
    assert randomize.resolve("train", 2.0, trained=PRESET).camera_pos == 2 * PRESET.camera_pos
    assert randomize.resolve("distractor", 0.0) == RandomizeConfig(distractor=True)
    with pytest.raises(ValueError, match="needs ranges"):
        randomize.resolve("off", only=["light"])
    with pytest.raises(ValueError, match="unknown randomisation parts"):
        randomize.resolve("default", only=["sky"])
    with pytest.raises(ValueError, match="light_diffuse must be < 1"):
        randomize.resolve("default", 5.0)


def test_warp_refuses_what_it_cannot_render():
    with pytest.raises(ValueError, match="warp.*ball_colour.*camera_fovy"):
        EnvConfig(render_backend="warp", randomize=PRESET)
    EnvConfig(
        render_backend="warp",
        randomize=RandomizeConfig(camera_pos=0.02, camera_angle=2.0, noise=0.03, distractor=True),
    )


def test_distractor_leaves_the_physics_alone(model):
    clean = load_model()
    assert clean.nbody == model.nbody - 1 and clean.ngeom == model.ngeom - 1
    runs = []
    for m in (clean, model):
        d, rng = mujoco.MjData(m), np.random.default_rng(0)
        for _ in range(100):
            d.ctrl[:] = rng.uniform(-3.0, 3.0, 6)
            mujoco.mj_step(m, d)
        runs.append((d.qpos.copy(), d.site_xpos[m.site("tip").id].copy()))
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)


# ---- draws ------------------------------------------------------------------------------------


def test_draws_same_key_same_and_differ_across_keys(model, scene, keys, draw, draws):
    again = jax.device_get(draw(keys))
    for a, b in zip(jax.tree.leaves(draws), jax.tree.leaves(again), strict=True):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(a, b)
    for leaf in jax.tree.leaves(draws):
        if not jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            assert not np.allclose(leaf[0], leaf[1]), leaf
    # A part's draws do not depend on which other parts are on.
    light = _draw(_randomizer(model, scene, PRESET.only(["light"])), keys)
    np.testing.assert_array_equal(light.look.light_dir, draws.look.light_dir)
    angle = np.degrees(np.arccos(draws.look.light_dir @ np.asarray(scene.light_dir)))
    assert np.all(angle <= PRESET.light_angle + 1e-3), angle


def test_env_draws_per_env_and_per_episode(vec_reset):
    """At reset, from the env's key, into `info`; the next episode (its `rng`) draws anew; the
    poses and balls stay the clean env's."""
    env = ReachEnv(EnvConfig(render=True, image_size=8, randomize=PRESET))
    reset = jax.jit(jax.vmap(env.reset_physics))
    key = jax.random.key(3)
    first = jax.device_get(reset(jax.random.split(key, 4)))
    again = jax.device_get(reset(jax.random.split(key, 4)))
    second = jax.device_get(reset(first.info["rng"]))
    light = [s.info[randomize.INFO_KEY].look.light_dir for s in (first, again, second)]
    np.testing.assert_array_equal(light[0], light[1])
    assert len(np.unique(light[0], axis=0)) == 4  # per env
    assert not np.any(np.all(light[0] == light[2], axis=1))  # per episode
    clean = jax.device_get(vec_reset(key))
    assert randomize.INFO_KEY not in clean.info
    np.testing.assert_array_equal(first.data.qpos, clean.data.qpos)
    np.testing.assert_array_equal(first.info["target_pos"], clean.info["target_pos"])
    # The distractor sits in the box, away from the ball, in every env.
    other = first.data.mocap_pos[:, env.randomizer.distractor_mocap]
    assert np.all((other >= np.asarray(BOX[0])) & (other <= np.asarray(BOX[1])))
    assert np.min(np.linalg.norm(other - first.info["target_pos"], axis=1)) > 0.05


# ---- frames -----------------------------------------------------------------------------------


def test_neutral_look_gives_the_clean_frames(scene, states, clean, looked):
    neutral = jax.device_get(looked(states, _full(scene, None)))
    for name in ("rgb", "depth", "seg"):
        np.testing.assert_array_equal(getattr(neutral, name), getattr(clean, name))


@pytest.mark.parametrize("part, geoms", [("ball", ("ball",)), ("floor", ("floor",))])
def test_a_colour_changes_only_its_geoms_pixels(
    model, scene, states, keys, clean, looked, part, geoms
):
    got = _render_part(model, scene, states, keys, looked, part)
    np.testing.assert_array_equal(got.seg, clean.seg)
    np.testing.assert_array_equal(got.depth, clean.depth)
    changed = np.any(got.rgb != clean.rgb, axis=-1)
    mine = np.isin(clean.seg, [model.geom(g).id for g in geoms])
    assert not np.any(changed & ~mine)
    assert np.mean(changed[mine]) > 0.5


def test_robot_colours_leave_ball_floor_and_sky(model, scene, states, keys, clean, looked):
    got = _render_part(model, scene, states, keys, looked, "robot")
    np.testing.assert_array_equal(got.seg, clean.seg)
    changed = np.any(got.rgb != clean.rgb, axis=-1)
    robot = ~np.isin(clean.seg, [-1, *(model.geom(g).id for g in ("ball", "floor", "distractor"))])
    assert not np.any(changed & ~robot) and np.mean(changed[robot]) > 0.5


def test_light_changes_shading_not_geometry(model, scene, states, keys, clean, looked):
    got = _render_part(model, scene, states, keys, looked, "light")
    np.testing.assert_array_equal(got.seg, clean.seg)
    np.testing.assert_array_equal(got.depth, clean.depth)
    changed = np.any(got.rgb != clean.rgb, axis=-1)
    assert not np.any(changed[clean.seg < 0])  # the background is not lit
    assert np.mean(changed[clean.seg >= 0]) > 0.5


def _ball_centroid(seg: np.ndarray, ball: int) -> np.ndarray:
    rows, cols = np.nonzero(seg == ball)
    return np.array([cols.mean(), rows.mean()])


def test_the_ball_moves_only_with_the_camera(model, scene, states, keys, draws, clean, looked):
    """Every part but the camera leaves the ball's pixels; the camera's moves them to the
    pinhole projection of the ball through the moved camera at its drawn field of view."""
    ball, cam = model.geom("ball").id, model.camera("front").id
    rand = _randomizer(model, scene, dataclasses.replace(PRESET.only(["camera"]), camera_pos=0.03))
    part_draws = _draw(rand, keys)
    moved = jax.device_get(jax.vmap(rand.view)(states, part_draws))
    got = jax.device_get(looked(moved, _full(scene, part_draws.look)))
    fovy = model.cam_fovy[cam]
    for i in range(N):
        before = _ball_centroid(clean.seg[i, 0], ball)
        after = _ball_centroid(got.seg[i, 0], ball)
        assert np.hypot(*(after - before)) > 0.5, (i, before, after)
        r, p = np.asarray(moved.cam_xmat[i, cam], np.float64), moved.cam_xpos[i, cam]
        c = r.T @ (np.asarray(moved.geom_xpos[i, ball], np.float64) - p)
        scale = float(part_draws.look.ray_scale[i, scene.cam_ids.index(cam)])
        f = (SIZE / 2) / (np.tan(np.radians(fovy) / 2) * scale)
        pinhole = np.array([f * c[0] / -c[2], -f * c[1] / -c[2]]) + SIZE / 2 - 0.5
        assert np.hypot(*(after - pinhole)) < 0.5, (i, after, pinhole)
    # All the other parts together: the same ball pixels.
    others = [p for p in randomize.GROUPS if p != "camera"]
    rand = _randomizer(model, scene, PRESET.only(others))
    still = jax.device_get(looked(states, _full(scene, _draw(rand, keys).look)))
    np.testing.assert_array_equal(still.seg == ball, clean.seg == ball)


def test_image_post_process(model, scene, draws, clean):
    rand = _randomizer(model, scene)
    develop = jax.jit(jax.vmap(rand.develop, in_axes=(0, 0, None)))
    neutral = dataclasses.replace(draws, image=np.tile(np.float32([0.0, 0.0, 1.0]), (N, 1)))
    np.testing.assert_array_equal(develop(clean.rgb, neutral, 0), clean.rgb)
    brighter = dataclasses.replace(draws, image=np.tile(np.float32([0.0, 0.1, 1.0]), (N, 1)))
    shift = np.asarray(develop(clean.rgb, brighter, 0), np.float32) - clean.rgb
    assert 24 < shift.mean() <= 26  # +0.1 of the range (25.5), rounded; less where it clips
    noisy = dataclasses.replace(draws, image=np.tile(np.float32([0.03, 0.0, 1.0]), (N, 1)))
    frames = [np.asarray(develop(clean.rgb, noisy, step)) for step in (1, 1, 2)]
    assert frames[0].dtype == np.uint8
    np.testing.assert_array_equal(frames[0], frames[1])  # the same step, the same noise
    assert np.mean(frames[0] != frames[2]) > 0.3  # a fresh pattern each step
    inside = (clean.rgb > 40) & (clean.rgb < 215)  # no clipping at 3 standard deviations
    error = frames[0][inside].astype(np.float32) - clean.rgb[inside]
    assert abs(error.mean()) < 0.3 and abs(error.std() / (0.03 * 255) - 1) < 0.05


def test_pallas_agrees_with_jax_under_randomisation(model, scene, states, draws, looked):
    """Every part on (colours, light, moved cameras, fields of view), Pallas's interpreter."""
    data = jax.vmap(_randomizer(model, scene).view)(states, draws)
    ref = jax.device_get(looked(data, draws.look))
    pallas = render_pallas.PallasRenderer(model, SIZE, SIZE, tile=(32, 64))
    got = jax.device_get(jax.jit(pallas)(data, draws.look))
    assert np.mean(got.seg == ref.seg) >= 0.999
    assert np.mean(np.all(got.rgb == ref.rgb, axis=-1)) >= 0.999
    assert len(np.unique(ref.seg)) >= 10  # most of the scene in view
