"""Batched analytic ray caster for MJX scenes made of primitive geoms, in pure JAX.

One primary ray per pixel, intersected in closed form with every rendered geom (plane, sphere,
capsule, ellipsoid, cylinder, box); the nearest hit wins. Each pixel gets a geom id (segmentation),
a depth and a Lambert-shaded colour. Everything is elementwise over `(C, H, W)` pixel arrays with
static shapes, so it jits, vmaps over environments and fuses into one XLA loop per camera.

Conventions (MuJoCo's):
- A camera looks along its local -z, y up, x right; `cam_fovy` is the vertical field of view.
  Pixel (row v, col u) is the ray through `((u + 0.5) - W/2, H/2 - (v + 0.5), -f)` with
  `f = (H/2) / tan(fovy/2)`; row 0 is the top of the image, as `mujoco.Renderer` gives.
- The ray direction is scaled so its camera-frame z is -1; the ray parameter `t` of a hit is
  then the distance along the camera's -z axis, which is MuJoCo's (planar) depth. Hits nearer
  than `znear` are discarded, as the OpenGL near plane does; misses get depth `zfar`
  (`m.vis.map.znear/zfar * m.stat.extent`, what `mujoco.Renderer` reports).
- Hits on the inside of a geom (camera inside it) are dropped, like MuJoCo's back-face culling;
  planes are seen from both sides, as MuJoCo's OpenGL renderer draws them.
- Geoms are rendered if their alpha is > 0 and their group is 0, 1 or 2 (MuJoCo's default
  `geomgroup`). The colour is the geom's rgba, or its material's if the geom rgba is the default
  (MuJoCo's rule). Alpha is otherwise ignored (opaque). Sites are not drawn.

Shading: `rgb = clip(colour * (ambient + diffuse * max(n . l, 0)))` with `l` the direction towards
the model's first directional light on the world body and `ambient` the headlight ambient plus the
lights' ambient. No shadows, no specular, no headlight diffuse. Misses get `BACKGROUND`.
A `Look` (per env, for domain randomisation: `mjx_reach.randomize`) replaces the colour table,
the light's direction and intensities, and scales each camera's rays for another field of view;
without one the program is the one with the scene's constants.

Per pixel and geom the hot loop does the ray's rotation into the geom frame (6 FMAs: the
direction's camera z is the constant -1), the closed-form test, and one integer `min` of a packed
key `[t's float bits above znear's | Lambert term | geom index]` (positive floats order like their
bits), so the loop carries one uint32 per pixel and the colour is gathered once at the end. Depth
keeps 32 - LAM_BITS - id_bits bits above znear's: 16 mantissa bits for this scene (relative error
< 1e-5). Per-(camera, geom) constants (`M = R_geom^T R_cam`, the camera origin and the light in
the geom frame, offsets) are computed once per env and packed into one `(C, K)` array. Cameras go
through a `lax.map`, so the geom loop is one fused XLA loop per camera with one output.
There are no per-geom early outs: in a dense, vectorised program they become selects and save
no work, so the per-test arithmetic is kept minimal instead.

`mjx_reach.render_pallas` runs the same per-pixel code as one fused Pallas kernel per batch,
with geoms culled per tile of pixels; the helpers it shares with this caster (`geom_coefs`,
`key_layout`, `decode_keys`, and `mjx_reach.render_hits`'s closed-form tests) are public: they
are the contract between the two. `mjx_reach.renderers.make_batch_renderer` picks a backend (this
caster, the Pallas kernel or MJX's Warp renderer, `mjx_reach.render_warp`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from mjx_reach.render_hits import (
    BOX,
    CAPSULE,
    CYLINDER,
    ELLIPSOID,
    GEOM_FRAME_TESTS,
    PLANE,
    SPHERE,
    SUPPORTED_TYPES,
    hit_sphere,
)

# Order of the unrolled geom loop: grouped by type so similar code sits together.
_TYPE_ORDER = (PLANE, BOX, CAPSULE, CYLINDER, ELLIPSOID, SPHERE)

BACKGROUND = (0.62, 0.70, 0.80)
VISIBLE_GROUPS = (0, 1, 2)
DEFAULT_CAMERAS = ("front", "wrist")
LAM_BITS = 8  # precision of the Lambert term in the packed hit key
EXACT = jax.lax.Precision.HIGHEST
"""Precision of every product of poses: at XLA's default an H100 multiplies in TF32 (10 mantissa
bits), which moved 24% of the JAX caster's depths by more than 1e-4 relative (up to 7%) from the
same caster on the CPU (docs/PERFORMANCE.md). These products are per env, not per pixel (their
cost on a GPU is not measured)."""
_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)


@struct.dataclass
class Scene:
    """Static per-model render data (built once by `make_scene`).

    The geom table and camera ids are Python metadata (static under jit), so the geom loop
    unrolls at trace time and sizes become compile-time constants.
    """

    ray_x: jax.Array  # (C, H, W) camera-frame ray x per pixel; the ray's z is -1.
    ray_y: jax.Array  # (C, H, W) camera-frame ray y per pixel.
    colour: jax.Array  # (2**id_bits, 3) float32 rgb per rendered index; background elsewhere.
    seg_ids: jax.Array  # (2**id_bits,) int32 geom id per rendered index; -1 elsewhere.
    ambient: jax.Array  # (3,) float32
    diffuse: jax.Array  # (3,) float32
    width: int = struct.field(pytree_node=False)
    height: int = struct.field(pytree_node=False)
    cam_ids: tuple[int, ...] = struct.field(pytree_node=False)  # (C,) model camera ids
    geom_ids: tuple[int, ...] = struct.field(pytree_node=False)  # rendered geoms, loop order
    geom_type: tuple[int, ...] = struct.field(pytree_node=False)  # mjtGeom per rendered geom
    geom_size: tuple[tuple[float, float, float], ...] = struct.field(pytree_node=False)
    light_dir: tuple[float, float, float] = struct.field(pytree_node=False)  # world, to light
    znear: float = struct.field(pytree_node=False)
    zfar: float = struct.field(pytree_node=False)
    id_bits: int = struct.field(pytree_node=False)  # bits of the rendered index in the key


@struct.dataclass
class Look:
    """Per-env render inputs that replace the scene's constants (domain randomisation,
    `mjx_reach.randomize`): one env's (a leading batch axis B when batched). A field left None
    keeps the scene's value, so the program computes only what is varied.

    colour: (2**id_bits, 3) float32, the scene's `colour` table with some rows changed;
    light_dir: (3,) unit world direction towards the light; ambient, diffuse: (3,) float32;
    ray_scale: (C,) float32 per camera, tan(fovy / 2) over the scene's (a field of view change
    scales every pixel ray's x and y).
    """

    colour: jax.Array | None = None
    light_dir: jax.Array | None = None
    ambient: jax.Array | None = None
    diffuse: jax.Array | None = None
    ray_scale: jax.Array | None = None


def neutral_look(scene: Scene) -> Look:
    """The scene's own values in every `Look` field: frames equal to `render`'s without one."""
    return Look(
        colour=scene.colour,
        light_dir=jnp.asarray(scene.light_dir, jnp.float32),
        ambient=scene.ambient,
        diffuse=scene.diffuse,
        ray_scale=jnp.ones(len(scene.cam_ids), jnp.float32),
    )


@struct.dataclass
class Frames:
    """Rendered images of C cameras (a leading batch axis B when batched).

    rgb: (C, H, W, 3) uint8; depth: (C, H, W) float32 distance along the camera's -z axis, like
    MuJoCo's depth (`zfar` where nothing is hit; relative precision ~1e-5 with the "jax"
    backend); seg: (C, H, W) int32 geom id, -1 where nothing is hit.
    """

    rgb: jax.Array
    depth: jax.Array
    seg: jax.Array


def _geom_colour(m: mujoco.MjModel, i: int) -> np.ndarray:
    """MuJoCo's rule: a geom rgba other than the default wins over the material's."""
    rgba, matid = np.asarray(m.geom_rgba[i], np.float64), int(m.geom_matid[i])
    if matid >= 0 and np.allclose(rgba, _DEFAULT_RGBA):
        return np.asarray(m.mat_rgba[matid], np.float64)
    return rgba


def _light(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(direction towards the light, diffuse, ambient) from the model's lights."""
    ambient = np.asarray(m.vis.headlight.ambient, np.float64).copy()
    to_light, diffuse = np.array([0.0, 0.0, 1.0]), np.zeros(3)
    found = False
    for i in range(m.nlight):
        if not m.light_active[i]:
            continue
        ambient += m.light_ambient[i]
        directional = int(m.light_type[i]) == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
        if directional and int(m.light_bodyid[i]) == 0 and not found:
            d = np.asarray(m.light_dir[i], np.float64)
            to_light, diffuse, found = -d / np.linalg.norm(d), np.asarray(m.light_diffuse[i]), True
    if not found:  # No world directional light: light from straight above with the headlight.
        diffuse = np.asarray(m.vis.headlight.diffuse, np.float64)
    return to_light, diffuse, ambient


def make_scene(
    mj_model: mujoco.MjModel,
    width: int,
    height: int,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
) -> Scene:
    """Build the static render data of a model for `width x height` images of `cameras`."""
    m = mj_model
    cam_ids = []
    for name in cameras:
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            raise ValueError(f"camera {name!r} not in the model")
        if int(m.cam_projection[cid]) != 0 or np.any(m.cam_sensorsize[cid] > 0):
            raise NotImplementedError(f"camera {name!r}: only fovy perspective cameras")
        cam_ids.append(cid)

    # Pixel rays in the camera frame, scaled to z = -1: (u + 0.5 - W/2) / f, (H/2 - v - 0.5) / f.
    u = np.arange(width, dtype=np.float64) + 0.5 - width / 2
    v = height / 2 - (np.arange(height, dtype=np.float64) + 0.5)
    ray_x, ray_y = [], []
    for cid in cam_ids:
        f = (height / 2) / math.tan(math.radians(float(m.cam_fovy[cid])) / 2)
        ray_x.append(np.broadcast_to(u[None, :] / f, (height, width)))
        ray_y.append(np.broadcast_to(v[:, None] / f, (height, width)))

    rendered = []
    for i in range(m.ngeom):
        if _geom_colour(m, i)[3] <= 0 or int(m.geom_group[i]) not in VISIBLE_GROUPS:
            continue
        if int(m.geom_type[i]) not in SUPPORTED_TYPES:
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i)
            raise NotImplementedError(f"geom {name!r}: type {int(m.geom_type[i])} not supported")
        rendered.append(i)
    rendered.sort(key=lambda i: (_TYPE_ORDER.index(int(m.geom_type[i])), i))

    id_bits = max(1, math.ceil(math.log2(len(rendered) + 1)))  # an index is left for "miss"
    if id_bits + LAM_BITS > 16:
        raise NotImplementedError(f"{len(rendered)} rendered geoms: at most 255")
    colour = np.tile(np.asarray(BACKGROUND), (1 << id_bits, 1))
    seg_ids = np.full(1 << id_bits, -1, np.int32)
    for j, i in enumerate(rendered):
        colour[j], seg_ids[j] = _geom_colour(m, i)[:3], i
    to_light, diffuse, ambient = _light(m)
    extent = float(m.stat.extent)
    return Scene(
        ray_x=jnp.asarray(np.stack(ray_x), jnp.float32),
        ray_y=jnp.asarray(np.stack(ray_y), jnp.float32),
        colour=jnp.asarray(colour, jnp.float32),
        seg_ids=jnp.asarray(seg_ids),
        ambient=jnp.asarray(ambient, jnp.float32),
        diffuse=jnp.asarray(diffuse, jnp.float32),
        width=int(width),
        height=int(height),
        cam_ids=tuple(cam_ids),
        geom_ids=tuple(rendered),
        geom_type=tuple(int(m.geom_type[i]) for i in rendered),
        geom_size=tuple(tuple(float(s) for s in m.geom_size[i]) for i in rendered),
        light_dir=tuple(float(x) for x in to_light),
        znear=float(m.vis.map.znear) * extent,
        zfar=float(m.vis.map.zfar) * extent,
        id_bits=id_bits,
    )


def geom_coefs(
    scene: Scene, data: mjx.Data, light_dir: jax.Array | None = None
) -> tuple[jax.Array, list[list[int]]]:
    """Per-(camera, geom) constants of the pixel loop, packed into one array.

    Args:
      scene, data: as `render`; light_dir: (3,) world direction towards the light, None: the
        scene's.

    Returns:
      k: (C, K) float32; slots[g]: the columns of rendered geom g, in the order its test reads
      them. Everything derived from the poses is computed here once, not per pixel.
    """
    gids = jnp.asarray(scene.geom_ids)
    cids = jnp.asarray(scene.cam_ids)
    r_g, p_g = data.geom_xmat[gids], data.geom_xpos[gids]  # (G, 3, 3), (G, 3)
    r_c, p_c = data.cam_xmat[cids], data.cam_xpos[cids]  # (C, 3, 3), (C, 3)
    light = jnp.asarray(scene.light_dir, jnp.float32) if light_dir is None else light_dir

    # Geom frame: d_local = M @ d_cam with M = R_g^T R_c; o = camera origin; l = light.
    rel = p_c[:, None, :] - p_g[None, :, :]  # (C, G, 3) geom -> camera, world frame
    m = jnp.einsum("gki,ckj->cgij", r_g, r_c, precision=EXACT)  # (C, G, 3, 3)
    o = jnp.einsum("gki,cgk->cgi", r_g, rel, precision=EXACT)  # (C, G, 3)
    l_g = jnp.einsum("gki,k->gi", r_g, light, precision=EXACT)  # (G, 3)
    # Camera frame (spheres): centre and light.
    c_c = -jnp.einsum("cki,cgk->cgi", r_c, rel, precision=EXACT)  # (C, G, 3)
    l_c = jnp.einsum("cki,k->ci", r_c, light, precision=EXACT)  # (C, 3)
    ones = jnp.ones(m.shape[:1], jnp.float32)

    cols: list[jax.Array] = []
    slots: list[list[int]] = []

    def add(*xs: jax.Array) -> None:
        slots[-1].extend(range(len(cols), len(cols) + len(xs)))
        cols.extend(xs)

    for g, (gtype, size) in enumerate(zip(scene.geom_type, scene.geom_size, strict=True)):
        slots.append([])
        if gtype == SPHERE:
            r = size[0]
            c, lc = c_c[:, g], l_c
            add(c[:, 0], c[:, 1], -c[:, 2], jnp.sum(c * c, axis=1) - r * r)
            add(lc[:, 0] / r, lc[:, 1] / r, -lc[:, 2] / r, jnp.sum(c * lc, axis=1) / r)
            continue
        mg, og, lg = m[:, g], o[:, g], l_g[g][None, :] * ones[:, None]  # (C,3,3) (C,3) (C,3)
        if gtype == ELLIPSOID:  # a unit sphere in coordinates scaled by 1 / size
            inv = 1.0 / np.asarray(size, np.float32)
            mg, og, lg = mg * inv[None, :, None], og * inv[None, :], lg * inv[None, :]
        add(*(mg[:, i, j] for i in range(3) for j in range(3)))
        if gtype == PLANE:
            add(og[:, 0], og[:, 1], og[:, 2], lg[:, 2])
        elif gtype == BOX:
            add(*(-size[i] - og[:, i] for i in range(3)), *(size[i] - og[:, i] for i in range(3)))
            add(lg[:, 0], lg[:, 1], lg[:, 2])
        elif gtype == CAPSULE:
            r = size[0]
            add(og[:, 0], og[:, 1], og[:, 2], lg[:, 0] / r, lg[:, 1] / r, lg[:, 2] / r)
            add(og[:, 0] ** 2 + og[:, 1] ** 2 - r * r)
        elif gtype == CYLINDER:
            r, h = size[0], size[1]
            add(og[:, 0], og[:, 1], lg[:, 0] / r, lg[:, 1] / r, lg[:, 2])
            add(og[:, 0] ** 2 + og[:, 1] ** 2 - r * r, -h - og[:, 2], h - og[:, 2])
        else:  # ELLIPSOID
            add(og[:, 0], og[:, 1], og[:, 2], lg[:, 0], lg[:, 1], lg[:, 2])
            add(jnp.sum(og * og, axis=1) - 1.0)
    return jnp.stack(cols, axis=1), slots


def render(scene: Scene, data: mjx.Data, look: Look | None = None) -> Frames:
    """Render the scene's cameras for one env.

    Args:
      scene: from `make_scene`.
      data: one env's `mjx.Data` with `geom_xpos (ngeom, 3)`, `geom_xmat (ngeom, 3, 3)`,
        `cam_xpos (ncam, 3)`, `cam_xmat (ncam, 3, 3)` up to date (after `mjx.kinematics` and
        `mjx.camlight`, or `mjx.forward`). vmap it for a batch.
      look: this env's colours, light and fields of view in place of the scene's; None: the
        scene's (the program is then the one without randomisation).

    Returns:
      Frames with rgb (C, H, W, 3) uint8, depth (C, H, W) float32, seg (C, H, W) int32.
    """
    look = Look() if look is None else look
    k, slots = geom_coefs(scene, data, look.light_dir)
    rays = (scene.ray_x, scene.ray_y)
    if look.ray_scale is not None:
        rays = tuple(r * look.ray_scale[:, None, None] for r in rays)
    # One camera at a time: the loop's output is materialised once, so XLA fuses the whole geom
    # loop into one kernel per camera instead of re-evaluating it inside each output's fusion
    # (depth, seg and 3 rgb channels: 5x the work on CPU).
    best = jax.lax.map(lambda a: _nearest_key(scene, slots, *a), (k, *rays))
    return decode_keys(scene, best, look)


def decode_keys(scene: Scene, best: jax.Array, look: Look | None = None) -> Frames:
    """Frames of packed keys `best` (..., C, H, W) uint32 (any leading axes), as `_nearest_key`
    makes them; colour and id are gathered once from small tables. `look` (one env's, so then
    `best` is (C, H, W); vmap for a batch) replaces the scene's colours and light."""
    look = Look() if look is None else look
    colour = scene.colour if look.colour is None else look.colour
    ambient = scene.ambient if look.ambient is None else look.ambient
    diffuse = scene.diffuse if look.diffuse is None else look.diffuse
    low, base, shift = key_layout(scene)
    idx = best & ((1 << scene.id_bits) - 1)
    hit_any = idx != (1 << scene.id_bits) - 1
    half = (1 << shift) >> 1  # decode t to the middle of its truncated interval
    t = jax.lax.bitcast_convert_type(((best >> low) << shift) + (base + half), jnp.float32)
    depth = jnp.where(hit_any, t, scene.zfar)
    lam = ((best >> scene.id_bits) & ((1 << LAM_BITS) - 1)).astype(jnp.float32)
    lam = lam / float((1 << LAM_BITS) - 1)
    shade = ambient + diffuse * lam[..., None]
    shade = jnp.where(hit_any[..., None], shade, 1.0)
    rgb = jnp.clip(colour[idx] * shade, 0.0, 1.0)
    rgb = (rgb * 255.0 + 0.5).astype(jnp.uint8)
    return Frames(rgb=rgb, depth=depth, seg=scene.seg_ids[idx])


def _nearest_key(
    scene: Scene, slots: list[list[int]], k: jax.Array, x: jax.Array, y: jax.Array
) -> jax.Array:
    """Packed key of the nearest hit per pixel of one camera.

    Args:
      slots, k: from `geom_coefs`, k for one camera: (K,); x, y: (H, W) its pixel rays.

    Returns:
      (H, W) uint32 keys `[ t's float bits above znear's | Lambert (LAM_BITS) | index ]`:
      positive floats order like their bit patterns, so the minimum key is the nearest hit and
      the loop carries one integer per pixel with one `min` per geom. A miss is all ones.
    """
    low, base, shift = key_layout(scene)
    far_key = np.uint32(0xFFFFFFFF)
    lam_scale = float((1 << LAM_BITS) - 1)
    best = jnp.full(x.shape, far_key, jnp.uint32)
    for g, (gtype, size) in enumerate(zip(scene.geom_type, scene.geom_size, strict=True)):
        q = [k[i] for i in slots[g]]  # scalars
        if gtype == SPHERE:
            t, hit, lam = hit_sphere(x, y, q)
        else:
            # Ray direction in the geom frame: M @ (x, y, -1).
            dx = q[0] * x + q[1] * y - q[2]
            dy = q[3] * x + q[4] * y - q[5]
            dz = q[6] * x + q[7] * y - q[8]
            t, hit, lam = GEOM_FRAME_TESTS[gtype](dx, dy, dz, q[9:], size)
        lam_q = (jnp.clip(lam, 0.0, 1.0) * lam_scale + 0.5).astype(jnp.uint32)
        t_bits = (jax.lax.bitcast_convert_type(t, jnp.uint32) - base) >> shift
        key = (t_bits << low) | (lam_q << scene.id_bits) | g
        valid = hit & (t > scene.znear) & (t < scene.zfar)
        best = jnp.minimum(best, jnp.where(valid, key, far_key))
    return best


def _float_bits(v: float) -> int:
    return int(np.asarray(v, np.float32).view(np.int32))


def key_layout(scene: Scene) -> tuple[int, int, int]:
    """(low, base, shift) of the packed key: t's float bits minus `base` (znear's), shifted right
    by `shift` to fit the 32 - low bits above the Lambert term and the index."""
    low = scene.id_bits + LAM_BITS
    base = _float_bits(scene.znear)
    span = _float_bits(scene.zfar) - base
    return low, base, max(0, span.bit_length() - (32 - low))
