"""Tests of the analytic ray caster (`mjx_reach.render`) against independent references: the pinhole
projection and ray-plane geometry in NumPy, MuJoCo's own OpenGL renderer (segmentation) and MJX's
Warp batch renderer.

One batch of random states and one jitted renderer are shared by the whole module (compiling is
most of the cost on CPU).
"""

import sys
import types
from importlib.resources import files

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from primitives_scene import PRIMITIVES_XML

from mjx_reach import render, renderers
from mjx_reach.env import make_pose_sampler

SIZE = 64  # the env's image size; the ball spans ~10-40 pixels of the front camera
N_STATES = 20
CAMERAS = ("front", "wrist")
MIN_PIXELS = 20  # objects smaller than this in MuJoCo's image are not compared
BALL_LOW, BALL_HIGH = (0.15, -0.25, 0.05), (0.4, 0.25, 0.35)


def _mujoco_renderer(m: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """`mujoco.Renderer` with segmentation on, on the GL backend conftest sets (MUJOCO_GL)."""
    renderer = mujoco.Renderer(m, height, width)
    renderer.enable_segmentation_rendering()
    return renderer


def _mujoco_geom_seg(m, states, cameras, height, width) -> np.ndarray:
    """MuJoCo's segmentation, geom ids (-1 elsewhere): (N, C, H, W) int32. Sites hidden."""
    option = mujoco.MjvOption()
    option.sitegroup[:] = 0  # the caster draws geoms only
    d = mujoco.MjData(m)
    out = np.zeros((states.qpos.shape[0], len(cameras), height, width), np.int32)
    renderer = _mujoco_renderer(m, height, width)
    try:
        for i in range(states.qpos.shape[0]):
            d.qpos[:] = np.asarray(states.qpos[i])
            d.mocap_pos[:] = np.asarray(states.mocap_pos[i])
            mujoco.mj_forward(m, d)
            for c, cam in enumerate(cameras):
                renderer.update_scene(d, camera=cam, scene_option=option)
                seg = renderer.render()  # (H, W, 2): object id, object type
                is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
                out[i, c] = np.where(is_geom, seg[..., 0], -1)
    finally:
        renderer.close()
    return out


def _ious(ref: np.ndarray, got: np.ndarray) -> list[tuple[int, int, float]]:
    """(object id, pixels in ref, IoU) for each object with >= MIN_PIXELS pixels in `ref`."""
    out = []
    for obj in np.unique(ref):
        n = int((ref == obj).sum())
        if obj >= 0 and n >= MIN_PIXELS:
            inter = np.sum((ref == obj) & (got == obj))
            union = np.sum((ref == obj) | (got == obj))
            out.append((int(obj), n, float(inter / union)))
    return out


def _rays(m: mujoco.MjModel, cam: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame pixel rays (x, y) with z = -1 from MuJoCo's pinhole model: (H, W) each."""
    f = (height / 2) / np.tan(np.deg2rad(m.cam_fovy[cam]) / 2)
    u = (np.arange(width) + 0.5 - width / 2) / f
    v = (height / 2 - (np.arange(height) + 0.5)) / f
    return np.broadcast_to(u[None, :], (height, width)), np.broadcast_to(
        v[:, None], (height, width)
    )


# ---- fixtures ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(files("mjx_reach") / "assets" / "ur3_reach.xml"))


@pytest.fixture(scope="module")
def make_states(mj_model):
    """Jitted `key -> mjx.Data` of N_STATES random poses (joints in [-pi, pi], ball in a box)."""
    sample = make_pose_sampler(mj_model, BALL_LOW, BALL_HIGH)
    return lambda key: sample(key, N_STATES)


@pytest.fixture(scope="module")
def states(make_states):
    return make_states(jax.random.key(0))


@pytest.fixture(scope="module")
def traced_renderer(mj_model):
    """`jit(make_batch_renderer(...))` counting its traces: (fn, counter dict)."""
    counter = {"traces": 0}
    batch_render = renderers.make_batch_renderer(mj_model, SIZE, SIZE, N_STATES, cameras=CAMERAS)

    def counted(data):
        counter["traces"] += 1
        return batch_render(data)

    return jax.jit(counted), counter


@pytest.fixture(scope="module")
def frames(traced_renderer, states) -> render.Frames:
    fn, _ = traced_renderer
    return jax.device_get(fn(states))


@pytest.fixture(scope="module")
def mujoco_seg(mj_model, states) -> np.ndarray:
    return _mujoco_geom_seg(mj_model, states, CAMERAS, SIZE, SIZE)


# ---- tests ------------------------------------------------------------------------------------


def test_shapes_and_dtypes(frames):
    assert frames.rgb.shape == (N_STATES, len(CAMERAS), SIZE, SIZE, 3)
    assert frames.rgb.dtype == np.uint8
    assert frames.depth.shape == (N_STATES, len(CAMERAS), SIZE, SIZE)
    assert frames.depth.dtype == np.float32
    assert frames.seg.shape == (N_STATES, len(CAMERAS), SIZE, SIZE)
    assert frames.seg.dtype == np.int32
    assert np.all(np.isfinite(frames.depth))


def test_scene_tables(mj_model):
    scene = render.make_scene(mj_model, 8, 6)
    assert scene.ray_x.shape == scene.ray_y.shape == (2, 6, 8)
    assert set(scene.geom_ids) == set(range(mj_model.ngeom))  # all 14 geoms are visible
    assert scene.cam_ids == (mj_model.camera("front").id, mj_model.camera("wrist").id)
    np.testing.assert_allclose(scene.zfar, mj_model.vis.map.zfar * mj_model.stat.extent)


def test_no_recompile_and_deterministic(traced_renderer, states, make_states, frames):
    fn, counter = traced_renderer
    again = jax.device_get(fn(states))
    other = jax.device_get(fn(make_states(jax.random.key(1))))
    assert counter["traces"] == 1
    for name in ("rgb", "depth", "seg"):
        np.testing.assert_array_equal(getattr(again, name), getattr(frames, name))
    assert not np.array_equal(other.seg, frames.seg)


def test_single_env_render_matches_batch(mj_model, states, frames):
    scene = render.make_scene(mj_model, SIZE, SIZE, CAMERAS)
    one = jax.device_get(jax.jit(render.render)(scene, jax.tree.map(lambda x: x[3], states)))
    np.testing.assert_array_equal(one.seg, frames.seg[3])
    np.testing.assert_array_equal(one.rgb, frames.rgb[3])


def test_images_look_sensible(mj_model, frames):
    front = frames.rgb[:, 0]
    assert len(np.unique(front.reshape(-1, 3), axis=0)) > 20  # shaded, not flat
    ball = frames.seg[:, 0] == mj_model.geom("ball").id
    red = front[ball].astype(int)
    assert np.all(red[:, 0] > 2 * red[:, 1]) and np.all(red[:, 0] > 2 * red[:, 2])
    sky = frames.rgb[frames.seg == -1].astype(float)
    np.testing.assert_allclose(
        sky, np.broadcast_to(np.array(render.BACKGROUND) * 255, sky.shape), atol=1
    )


def test_ball_centroid_matches_pinhole_projection(mj_model, states, frames):
    """(a) The ball mask's centroid is the projected ball centre, where the ball is unoccluded."""
    ball, cam = mj_model.geom("ball").id, mj_model.camera("front").id
    radius = mj_model.geom_size[ball][0]
    rx, ry = _rays(mj_model, cam, SIZE, SIZE)
    counted, errors = 0, []
    for i in range(N_STATES):
        r_cam = np.asarray(states.cam_xmat[i, cam], np.float64)
        c = r_cam.T @ (np.asarray(states.geom_xpos[i, ball], np.float64) - states.cam_xpos[i, cam])
        # Unoccluded ball mask, by NumPy ray-sphere tests through the pixel centres.
        d = np.stack([rx, ry, -np.ones_like(rx)], -1)
        b = d @ c
        alone = b * b - np.sum(d * d, -1) * (c @ c - radius**2) >= 0
        mask = frames.seg[i, 0] == ball
        on_border = alone[0].any() or alone[-1].any() or alone[:, 0].any() or alone[:, -1].any()
        if not alone.any() or on_border or not np.array_equal(mask, alone):
            continue  # out of view, cut by the border, or occluded
        f = (SIZE / 2) / np.tan(np.deg2rad(mj_model.cam_fovy[cam]) / 2)
        u = SIZE / 2 - 0.5 + f * c[0] / -c[2]
        v = SIZE / 2 - 0.5 - f * c[1] / -c[2]
        rows, cols = np.nonzero(mask)
        errors.append(np.hypot(cols.mean() - u, rows.mean() - v))
        counted += 1
    assert counted >= 15, f"only {counted} of {N_STATES} states had an unoccluded ball"
    assert max(errors) < 0.5, errors  # measured: 19 states count, max error 0.27 px


def test_depth_is_planar_distance(mj_model, states, frames):
    """Floor pixels of the front camera: depth is the distance along the camera's -z axis."""
    cam, floor = mj_model.camera("front").id, mj_model.geom("floor").id
    rx, ry = _rays(mj_model, cam, SIZE, SIZE)
    for i in range(0, N_STATES, 5):
        r_cam = np.asarray(states.cam_xmat[i, cam], np.float64)
        p = np.asarray(states.cam_xpos[i, cam], np.float64)
        d_world = np.stack([rx, ry, -np.ones_like(rx)], -1) @ r_cam.T  # camera z of d is -1
        t = -p[2] / d_world[..., 2]  # floor z = 0, so t is the planar depth
        mask = frames.seg[i, 0] == floor
        assert mask.sum() > 500
        np.testing.assert_allclose(frames.depth[i, 0][mask], t[mask], rtol=3e-4)
    assert np.all(
        frames.depth[frames.seg == -1] == np.float32(render.make_scene(mj_model, 1, 1).zfar)
    )


@pytest.mark.mujoco_gl
def test_segmentation_matches_mujoco_renderer(mujoco_seg, frames):
    """(b) Per-object mask IoU >= 0.9 against MuJoCo's OpenGL renderer, both cameras."""
    worst = []
    for c in range(len(CAMERAS)):
        for i in range(N_STATES):
            for obj, n, iou in _ious(mujoco_seg[i, c], frames.seg[i, c]):
                worst.append((iou, CAMERAS[c], i, obj, n))
    worst.sort()
    assert len(worst) > 100
    assert worst[0][0] >= 0.9, worst[:5]
    assert np.mean(mujoco_seg == frames.seg) > 0.995


def test_warp_backend_agrees(mj_model, states, frames):
    """(c) MJX's Warp batch renderer gives the same segmentation on >= 98% of pixels."""
    try:
        warp_render = renderers.make_batch_renderer(mj_model, SIZE, SIZE, N_STATES, backend="warp")
    except ImportError as e:
        pytest.skip(f"warp-lang is not installed ({e})")
    warp = jax.device_get(jax.jit(warp_render)(states))
    assert warp.rgb.shape == frames.rgb.shape and warp.rgb.dtype == np.uint8
    assert warp.depth.dtype == np.float32 and warp.seg.dtype == np.int32
    # Warp draws planes from their front side only (MuJoCo's ray rule); MuJoCo's OpenGL renderer
    # and ours also draw the floor's underside, which a wrist camera below the floor sees.
    above = np.asarray(states.cam_xpos[:, mj_model.camera("wrist").id, 2]) > 0
    assert above.sum() >= 15
    assert np.mean(warp.seg[:, 0] == frames.seg[:, 0]) >= 0.98
    assert np.mean(warp.seg[above] == frames.seg[above]) >= 0.98
    both = (warp.seg == frames.seg) & (frames.seg >= 0)
    np.testing.assert_allclose(warp.depth[both], frames.depth[both], rtol=2e-3)
    assert np.all(warp.depth[warp.seg == -1] == frames.depth[frames.seg == -1][0])


def test_warp_missing_gives_install_hint(mj_model, monkeypatch):
    monkeypatch.setitem(sys.modules, "warp", None)  # `import warp` raises ImportError
    with pytest.raises(ImportError, match=r'pip install -e "\.\[warp\]"'):
        renderers.make_batch_renderer(mj_model, 8, 8, 2, backend="warp")
    with pytest.raises(ValueError, match="backend"):
        renderers.make_batch_renderer(mj_model, 8, 8, 2, backend="opengl")


@pytest.mark.mujoco_gl
def test_all_primitive_types_match_mujoco():
    """Sphere, capsule, box, cylinder, ellipsoid and plane against MuJoCo on a non-square image;
    a group-3 geom and a transparent one are not rendered."""
    m = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    width, height, cams = 56, 40, ("top", "side")  # not square: fovy is the vertical one
    scene = render.make_scene(m, width, height, cams)
    assert m.geom("hidden").id not in scene.geom_ids and m.geom("clear").id not in scene.geom_ids
    out = jax.device_get(jax.jit(render.render)(scene, mjx.put_data(m, d)))
    pose = types.SimpleNamespace(qpos=d.qpos[None], mocap_pos=d.mocap_pos[None])
    ref = _mujoco_geom_seg(m, pose, cams, height, width)[0]
    assert out.seg.shape == ref.shape == (2, height, width)
    seen = set()
    for c in range(len(cams)):
        for obj, _, iou in _ious(ref[c], out.seg[c]):
            assert iou >= 0.9, (cams[c], m.geom(obj).name, iou)
            seen.add(m.geom(obj).name)
    assert seen == {"floor", "sphere", "capsule", "box", "cylinder", "ellipsoid"}
