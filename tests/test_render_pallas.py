"""Tests of the fused Pallas ray caster (`mjx_reach.render_pallas`) against the plain JAX caster.

On a CPU the kernel runs in Pallas's interpreter (selected automatically), so small images keep
these quick; the bounding rectangles the kernel culls with are checked at full size in plain JAX.
"""

from importlib.resources import files

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from primitives_scene import PRIMITIVES_XML

from mjx_reach import render, render_pallas, renderers
from mjx_reach.env import make_pose_sampler

SIZE = 32  # tiles of 16 x 16: 4 per camera
N_STATES = 8
BALL_LOW, BALL_HIGH = (0.15, -0.25, 0.05), (0.4, 0.25, 0.35)


@pytest.fixture(scope="module")
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(files("mjx_reach") / "assets" / "ur3_reach.xml"))


@pytest.fixture(scope="module")
def make_states(mj_model):
    """Jitted `(key, n) -> mjx.Data` of n random poses (joints in [-pi, pi], ball in a box)."""
    return make_pose_sampler(mj_model, BALL_LOW, BALL_HIGH)


@pytest.fixture(scope="module")
def states(make_states):
    return make_states(jax.random.key(0), N_STATES)


@pytest.fixture(scope="module")
def jax_caster(mj_model):
    return jax.jit(renderers.make_batch_renderer(mj_model, SIZE, SIZE, N_STATES, backend="jax"))


@pytest.fixture(scope="module")
def reference(jax_caster, states) -> render.Frames:
    return jax.device_get(jax_caster(states))


@pytest.fixture(scope="module")
def traced_pallas(mj_model):
    """`jit(make_batch_renderer(..., backend="pallas"))` counting its traces."""
    counter = {"traces": 0}
    fn = renderers.make_batch_renderer(mj_model, SIZE, SIZE, N_STATES, backend="pallas")

    def counted(data):
        counter["traces"] += 1
        return fn(data)

    return jax.jit(counted), counter


@pytest.fixture(scope="module")
def frames(traced_pallas, states) -> render.Frames:
    fn, _ = traced_pallas
    return jax.device_get(fn(states))


def _assert_agrees(got: render.Frames, ref: render.Frames, slack: np.ndarray) -> None:
    assert got.rgb.shape == ref.rgb.shape and got.rgb.dtype == np.uint8
    assert got.depth.dtype == np.float32 and got.seg.dtype == np.int32
    same = got.seg == ref.seg
    assert np.mean(same) >= 0.999, np.mean(same)
    # Bitwise equal on the CPU (Pallas interpreter). On a GPU, Triton and XLA contract and order
    # float ops differently, and where a ray grazes a geom that moves the depth: an H200 run had
    # 0.134% of same-geom pixels beyond 1e-4 relative (an H100 run a worst 3.8e-3). So every
    # same-geom pixel's depth must be the JAX caster's for a ray within RAY_SLACK of its own.
    agrees = render_pallas.depth_agrees(got, ref, slack)
    assert np.all(agrees[same]), np.flatnonzero(~agrees & same)[:10]
    rel = np.abs(got.depth[same] - ref.depth[same]) / np.abs(ref.depth[same])
    assert rel.max() <= 1e-2, rel.max()
    assert np.mean(np.all(got.rgb == ref.rgb, axis=-1)) >= 0.999


@pytest.fixture(scope="module")
def slack(jax_caster, states) -> np.ndarray:
    return np.asarray(render_pallas.depth_slack(jax_caster, states))


def test_matches_jax_caster(frames, reference, slack):
    assert frames.seg.shape == (N_STATES, 2, SIZE, SIZE)
    _assert_agrees(frames, reference, slack)
    assert len(np.unique(reference.seg)) >= 8  # the states show most of the arm


@pytest.mark.parametrize("error", [1e-3, -1e-3])
def test_the_depth_check_sees_any_one_geom_off_by_a_tenth_of_a_percent(
    frames, reference, slack, error
):
    for geom in np.unique(reference.seg[reference.seg >= 0]):
        wrong = frames.seg == geom
        off = frames.replace(depth=np.where(wrong, frames.depth * (1 + error), frames.depth))
        with pytest.raises(AssertionError):
            _assert_agrees(off, reference, slack)


def test_jits_once(traced_pallas, states, make_states, frames, jax_caster):
    fn, counter = traced_pallas
    other = make_states(jax.random.key(1), N_STATES)
    again, new = jax.device_get(fn(states)), jax.device_get(fn(other))
    assert counter["traces"] == 1
    np.testing.assert_array_equal(again.seg, frames.seg)
    ref = jax.device_get(jax_caster(other))
    _assert_agrees(new, ref, np.asarray(render_pallas.depth_slack(jax_caster, other)))


def test_culling_never_changes_a_key(mj_model, states, frames):
    full = render_pallas.PallasRenderer(mj_model, SIZE, SIZE, cull=False)
    unculled = jax.device_get(jax.jit(full)(states))
    for name in ("rgb", "depth", "seg"):
        np.testing.assert_array_equal(getattr(frames, name), getattr(unculled, name))
    culled = render_pallas.PallasRenderer(mj_model, 64, 64)
    tests = np.asarray(jax.jit(culled.tests_per_tile)(states))
    assert tests.mean() < 0.5 * len(culled.scene.geom_ids)  # most (tile, geom) pairs skipped


def test_bounding_rectangles_cover_every_hit(mj_model, make_states):
    """At full size, in plain JAX: every pixel a geom's test hits lies in its rectangle."""
    size, n = 64, 96
    pr = render_pallas.PallasRenderer(mj_model, size, size)
    sc = pr.scene
    u = np.arange(size, dtype=np.float32)[None, :]
    v = np.arange(size, dtype=np.float32)[:, None]

    def outside(d):  # pixels hit outside their geom's rectangle, all geoms and cameras
        k, slots = render.geom_coefs(sc, d)
        rects = pr._rects(d)  # (C, G, 4)

        def camera(k, x, y, rects):
            bad = 0
            for g, (gtype, size_g) in enumerate(zip(sc.geom_type, sc.geom_size, strict=True)):
                q = [k[i] for i in slots[g]]
                hit = render_pallas._geom_key(sc, g, gtype, size_g, q, x, y)
                r = rects[g]
                inside = (u >= r[0]) & (u <= r[1]) & (v >= r[2]) & (v <= r[3])
                bad += jnp.sum((hit != render_pallas.KEY_MISS) & ~inside)
            return bad

        return jnp.sum(jax.vmap(camera)(k, sc.ray_x, sc.ray_y, rects))

    bad = jax.jit(jax.vmap(outside))(make_states(jax.random.key(2), n))
    assert int(jnp.sum(bad)) == 0


def test_all_primitive_types_and_padded_tiles():
    """Every geom type, a non-square image that the tiles do not divide (padded, then cut)."""
    m = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    width, height, cams = 56, 40, ("top", "side")
    data = jax.tree.map(lambda x: x[None], mjx.put_data(m, d))
    caster = jax.jit(renderers.make_batch_renderer(m, width, height, 1, cameras=cams))
    ref = jax.device_get(caster(data))
    pr = render_pallas.PallasRenderer(m, width, height, cams, tile=(16, 16))
    got = jax.device_get(jax.jit(pr)(data))
    assert got.seg.shape == (1, 2, height, width)
    _assert_agrees(got, ref, np.asarray(render_pallas.depth_slack(caster, data)))
    # Every drawn geom (all but the scene's hidden group-3 and transparent ones) is in view.
    drawn = set(render.make_scene(m, width, height, cams).geom_ids)
    assert drawn == set(range(6))
    assert set(np.unique(ref.seg)) - {-1} == drawn


def test_options_are_checked(mj_model):
    with pytest.raises(ValueError, match="powers of two"):
        render_pallas.PallasRenderer(mj_model, 32, 32, tile=(12, 16))
    with pytest.raises(ValueError, match="num_warps"):
        render_pallas.PallasRenderer(mj_model, 32, 32, num_warps=3)


def test_lowers_to_one_triton_kernel(mj_model, states):
    """The GPU lowering (Triton IR) is built on any host with jaxlib <= 0.10.2, which keeps
    Triton's compilation for XLA; later jaxlibs compile during lowering and need the GPU."""
    from jax._src.lib import version as jaxlib_version

    if jaxlib_version > (0, 10, 2) and jax.default_backend() != "gpu":
        pytest.skip("this jaxlib compiles Triton kernels at lowering time: needs a GPU")
    pr = render_pallas.PallasRenderer(mj_model, 64, 64, interpret=False)
    text = jax.jit(pr).trace(states).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("triton") >= 1
    assert text.count("stablehlo.custom_call") == 1
