"""The analytic ray caster of `mjx_reach.render` as one fused Pallas kernel (Triton on a GPU).

Same per-pixel code and the same packed key as `render.render`: one program per (env, camera,
tile of TH x TW pixels) runs the unrolled geom loop over its tile with a running `min` of the key
in registers and writes only that key (int32) per pixel; the decode into colour, depth and seg
(`render.decode_keys`) stays in plain JAX, so XLA fuses it with whatever reads the frames and drops
the outputs nobody reads.

Per (env, camera) the kernel reads one row of float32 constants, by scalar loads:
- the `(C, K)` array of `render.geom_coefs` (vmapped over envs, outside the kernel): each geom's
  `M = R_geom^T R_cam`, camera origin and light in the geom frame, offsets;
- 4 more columns per geom other than a plane: the screen-space bounding rectangle of the geom in
  pixel coordinates `[u_lo, u_hi, v_lo, v_hi]` (column u, row v of pixel centres);
- with a per-env `render.Look` that varies the field of view, one more: the camera's ray scale,
  which the kernel multiplies its rays by (the look's light is in the geom constants already, its
  colours in the decode).

Culling: a program skips a geom (a real branch, `lax.cond` -> `scf.if`, uniform over the
program so no divergence) when that rectangle misses its tile. The rectangle bounds the convex
hull of a few balls that holds the geom: a sphere or an ellipsoid (one ball of its largest
radius), a capsule or a cylinder (the two balls of radius r at the ends of its axis) or a box (its
8 corners, balls of radius 0). Perspective projection keeps convex hulls
while every ball is in front of the camera, so the rectangle is the union of the balls' projected
extents, each from the two planes through the camera tangent to the ball (closed form). When a
ball is not well in front, the rectangle bounds x / depth over the balls' camera-frame bounding box
cut at `znear` (hits nearer than that are dropped); a geom wholly nearer than `znear` is skipped
everywhere. The rectangle has a 0.05 px margin, so culling never changes a key (the tests check
every hit pixel against it). At 64x64 and 16x16 tiles this leaves ~2.5 of the 14 geom tests per
pixel of the front camera and ~2 of the wrist camera's (random poses).

On a backend other than GPU, `pl.pallas_call(..., interpret=True)` runs the same kernel in
Pallas's interpreter (slow: for tests), and its frames equal the JAX caster's bit for bit. On a
GPU, Triton and XLA compile the same float ops differently, and where a ray grazes a geom (a
silhouette, a face seen edge-on) the depth's slope along the ray diverges, so there the two may
differ by what a slightly different ray changes: `depth_agrees` is the check of that.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import warnings
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton
from mujoco import mjx

from mjx_reach import render, render_hits
from mjx_reach.render import DEFAULT_CAMERAS, EXACT, LAM_BITS, Frames, Scene
from mjx_reach.render_hits import BOX, CAPSULE, CYLINDER, ELLIPSOID, PLANE, SPHERE

# (rows, cols) per program, powers of two (Triton block shapes), and warps per program: the best
# of a sweep on one H100 at 8192 envs (bench/render_only.py, docs/PERFORMANCE.md).
DEFAULT_TILE = (8, 16)
DEFAULT_NUM_WARPS = 2
KEY_MISS = 2**31 - 1  # int32 key of a pixel that hits nothing (the uint32 key 0xFFFFFFFF)
_SIGN = -(2**31)  # key_int32 = key_uint32 ^ 2**31 keeps the order under a signed min
_BIG = 1e9  # "the whole screen" in pixel units
_MARGIN_PX = 0.05  # slack of a bounding rectangle, in pixels
_TRITON_DEPRECATION = r"The Pallas Triton backend is deprecated"


RAY_SLACK = 1e-4
"""Ray direction error (rad) the depth check allows: 1/200 of a pixel's pitch at 32x32, far
below what a wrong hit test or camera would show, and ~1000x float32's rounding of a direction."""
DEPTH_RTOL = 1e-4  # relative depth tolerance of a well-conditioned pixel (a key keeps ~1.5e-5)


def depth_slack(
    render_fn: Callable[[mjx.Data], Frames], data: mjx.Data, angle: float = RAY_SLACK
) -> jax.Array:
    """How far `render_fn`'s depth moves when every camera turns by +-`angle` (rad) about its
    own x and y axes: per pixel the largest change, (B, C, H, W) float32 for a batch `data`.

    Near zero where the depth is well-conditioned; large at grazing hits, where float rounding
    moves the depth most.
    """
    depth = render_fn(data).depth
    slack = jnp.zeros_like(depth)
    for i, j in ((1, 2), (0, 2)):  # about the camera's x, then y axis
        for a in (angle, -angle):
            turn = np.eye(3, dtype=np.float32)
            turn[i, i] = turn[j, j] = math.cos(a)
            turn[i, j], turn[j, i] = -math.sin(a), math.sin(a)
            turned = data.replace(cam_xmat=jnp.matmul(data.cam_xmat, turn, precision=EXACT))
            slack = jnp.maximum(slack, jnp.abs(render_fn(turned).depth - depth))
    return slack


def depth_agrees(got: Frames, ref: Frames, slack: np.ndarray) -> np.ndarray:
    """Per pixel, whether `got` hits the geom `ref` (the JAX caster's frames) hits, at `ref`'s
    depth within `DEPTH_RTOL` plus `slack` (`depth_slack` of the JAX caster): the depth of a
    ray within `RAY_SLACK` of the pixel's."""
    error = np.abs(np.asarray(got.depth) - np.asarray(ref.depth))
    return (got.seg == ref.seg) & (error <= DEPTH_RTOL * np.asarray(ref.depth) + slack)


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Static layout of one (env, camera) row of kernel constants."""

    slots: tuple[tuple[int, ...], ...]  # per rendered geom: its `_geom_coefs` columns
    rect_col: tuple[int | None, ...]  # per rendered geom: first of its 4 rectangle columns
    n_cols: int
    scale_col: int | None = None  # the camera's ray scale (`render.Look.ray_scale`), if varied


def _balls(gtype: int, size: tuple[float, float, float]) -> list[tuple[tuple[float, ...], float]]:
    """Balls (centre in the geom frame, radius) whose convex hull holds the geom; [] for planes."""
    if gtype == PLANE:
        return []
    if gtype == SPHERE:
        return [((0.0, 0.0, 0.0), size[0])]
    if gtype == ELLIPSOID:
        return [((0.0, 0.0, 0.0), max(size))]
    if gtype in (CAPSULE, CYLINDER):  # end balls: each end cap / disc lies in one
        return [((0.0, 0.0, -size[1]), size[0]), ((0.0, 0.0, size[1]), size[0])]
    if gtype == BOX:
        signs = itertools.product((-1.0, 1.0), repeat=3)
        return [(tuple(s * h for s, h in zip(sg, size, strict=True)), 0.0) for sg in signs]
    raise NotImplementedError(f"geom type {gtype}")


def _pow2(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


class PallasRenderer:
    """`fn(data) -> Frames` for a batch of envs' `mjx.Data` (leading axis B), as
    `renderers.make_batch_renderer(..., backend="pallas")` returns it.

    Args:
      mj_model, width, height, cameras: as `render.make_scene`.
      tile: (rows, cols) of pixels per program, powers of two; the image is padded up to whole
        tiles (the padding is computed and dropped).
      num_warps: Triton warps per program.
      cull: skip geoms whose bounding rectangle misses the tile (False: every geom everywhere;
        the keys are the same).
      interpret: run Pallas's interpreter; None: when JAX's default backend is not a GPU.
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        width: int,
        height: int,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        tile: tuple[int, int] = DEFAULT_TILE,
        num_warps: int = DEFAULT_NUM_WARPS,
        cull: bool = True,
        interpret: bool | None = None,
    ):
        th, tw = (int(s) for s in tile)
        if not (_pow2(th) and _pow2(tw)):
            raise ValueError(f"tile sides must be powers of two, got {tile}")
        if not _pow2(num_warps):
            raise ValueError(f"num_warps must be a power of two, got {num_warps}")
        self.scene: Scene = render.make_scene(mj_model, width, height, cameras)
        self.tile = (th, tw)
        self.num_warps = int(num_warps)
        self.cull = bool(cull)
        self.interpret = interpret
        sc = self.scene
        self.focal = tuple(
            (height / 2) / math.tan(math.radians(float(mj_model.cam_fovy[c])) / 2)
            for c in sc.cam_ids
        )
        self.n_tiles = (-(-height // th), -(-width // tw))  # (rows, cols) of tiles
        pad_h, pad_w = self.n_tiles[0] * th - height, self.n_tiles[1] * tw - width
        pad = ((0, 0), (0, pad_h), (0, pad_w))
        self._ray_x = jnp.pad(sc.ray_x, pad, mode="edge")  # (C, Hp, Wp)
        self._ray_y = jnp.pad(sc.ray_y, pad, mode="edge")

        # Flat list of bounding balls, grouped by geom (static).
        ball_geom, ball_off, ball_r, self._ball_range = [], [], [], []
        for g, (gtype, size) in enumerate(zip(sc.geom_type, sc.geom_size, strict=True)):
            balls = _balls(gtype, size)
            self._ball_range.append((len(ball_geom), len(ball_geom) + len(balls)))
            for off, r in balls:
                ball_geom.append(sc.geom_ids[g])
                ball_off.append(off)
                ball_r.append(r)
        self._ball_geom = np.asarray(ball_geom, np.int32)
        self._ball_off = np.asarray(ball_off, np.float32).reshape(-1, 3)
        self._ball_r = np.asarray(ball_r, np.float32)
        self._layouts: dict[bool, _Layout] = {}  # by whether the rays are scaled per env
        # jax >= 0.11 warns at every lowering of a Triton pallas_call that the backend is
        # deprecated; that warning only, as a DeprecationWarning.
        warnings.filterwarnings("ignore", message=_TRITON_DEPRECATION, category=DeprecationWarning)

    # ---- per-env constants (plain JAX, vmapped over envs) --------------------------------------

    def _rects(self, data: mjx.Data, ray_scale: jax.Array | None = None) -> jax.Array:
        """(C, G, 4) float32 bounding rectangles [u_lo, u_hi, v_lo, v_hi] in pixel coordinates
        for one env; planes get the whole screen (they are never culled). `ray_scale` (C,):
        `render.Look.ray_scale` (the focal length is divided by it)."""
        sc = self.scene
        n_geom, n_cam = len(sc.geom_ids), len(sc.cam_ids)
        everywhere = jnp.array([-_BIG, _BIG, -_BIG, _BIG], jnp.float32)
        if len(self._ball_geom) == 0:
            return jnp.broadcast_to(everywhere, (n_cam, n_geom, 4))
        cids = jnp.asarray(sc.cam_ids)
        r_c, p_c = data.cam_xmat[cids], data.cam_xpos[cids]  # (C, 3, 3), (C, 3)
        gid = jnp.asarray(self._ball_geom)
        centre = data.geom_xpos[gid] + jnp.einsum(
            "bij,bj->bi", data.geom_xmat[gid], jnp.asarray(self._ball_off), precision=EXACT
        )  # (NB, 3) world
        c = jnp.einsum(
            "cki,cbk->cbi", r_c, centre[None] - p_c[:, None], precision=EXACT
        )  # (C, NB, 3) camera
        radius = jnp.asarray(self._ball_r) * (1.0 + 1e-4) + 1e-6
        x, y, d = c[..., 0], c[..., 1], -c[..., 2]  # d: depth along the view axis
        front = d > 1.01 * radius + 1e-4  # well in front of the camera plane
        den = jnp.where(front, d * d - radius * radius, 1.0)

        def extent(a):  # slopes a/d of the two planes through the camera tangent to the ball
            sq = jnp.sqrt(jnp.maximum(a * a + den, 0.0))
            return (a * d - radius * sq) / den, (a * d + radius * sq) / den

        (x_lo, x_hi), (y_lo, y_hi) = extent(x), extent(y)
        f = jnp.asarray(self.focal, jnp.float32)[:, None]
        if ray_scale is not None:
            f = f / ray_scale[:, None]
        u0, v0 = sc.width / 2 - 0.5, sc.height / 2 - 0.5
        zn = sc.znear * (1.0 - 1e-4)
        nothing = jnp.array([_BIG, -_BIG, _BIG, -_BIG], jnp.float32)
        rows = []
        for g in range(n_geom):
            lo, hi = self._ball_range[g]
            if lo == hi:
                rows.append(jnp.broadcast_to(everywhere, (n_cam, 4)))
                continue
            b = slice(lo, hi)
            # All balls in front: the union of their projections bounds the hull's.
            s_front = (
                jnp.min(x_lo[:, b], axis=1),
                jnp.max(x_hi[:, b], axis=1),
                jnp.min(y_lo[:, b], axis=1),
                jnp.max(y_hi[:, b], axis=1),
            )
            # Otherwise the visible part lies in the balls' camera-frame bounding box cut to
            # depths past znear; x / depth over that box is extreme at its corners.
            near = jnp.maximum(jnp.min(d[:, b] - radius[b], axis=1), zn)
            far = jnp.max(d[:, b] + radius[b], axis=1)
            s_box = []
            for a in (x, y):
                a_lo = jnp.min(a[:, b] - radius[b], axis=1)
                a_hi = jnp.max(a[:, b] + radius[b], axis=1)
                s_box += [
                    jnp.minimum(a_lo / near, a_lo / far),
                    jnp.maximum(a_hi / near, a_hi / far),
                ]
            all_front = jnp.all(front[:, b], axis=1)
            sx_lo, sx_hi, sy_lo, sy_hi = (
                jnp.where(all_front, sf, sb) for sf, sb in zip(s_front, s_box, strict=True)
            )
            rect = jnp.stack(
                [
                    u0 + f[:, 0] * sx_lo - _MARGIN_PX,
                    u0 + f[:, 0] * sx_hi + _MARGIN_PX,
                    v0 - f[:, 0] * sy_hi - _MARGIN_PX,
                    v0 - f[:, 0] * sy_lo + _MARGIN_PX,
                ],
                axis=1,
            )  # (C, 4)
            rect = jnp.clip(rect, -_BIG, _BIG)
            rect = jnp.where((far < zn)[:, None], nothing, rect)  # wholly nearer than znear
            rows.append(rect)
        return jnp.stack(rows, axis=1)

    def constants(
        self, data: mjx.Data, look: render.Look | None = None
    ) -> tuple[jax.Array, _Layout]:
        """(B, C, n_cols) float32 kernel constants of a batch of envs, and their layout.

        `look` (leading axis B): the envs' light directions go into the geom constants, their
        ray scales (if given) into one more column per camera; its colours are the decode's."""
        sc = self.scene
        look = render.Look() if look is None else look
        scaled = look.ray_scale is not None
        found: list = []

        def one(d, look):
            k, slots = render.geom_coefs(sc, d, look.light_dir)
            found.append(slots)
            rects = self._rects(d, look.ray_scale)  # (C, G, 4)
            culled = [g for g, t in enumerate(sc.geom_type) if t != PLANE]
            cols = [k, rects[:, culled].reshape(k.shape[0], -1)]
            if scaled:
                cols.append(look.ray_scale[:, None])
            return jnp.concatenate(cols, axis=1)

        out = jax.vmap(one)(data, look)
        slots = found[0]
        n_k = out.shape[-1] - 4 * sum(t != PLANE for t in sc.geom_type) - scaled
        rect_col, j = [], 0
        for t in sc.geom_type:
            if t == PLANE:
                rect_col.append(None)
            else:
                rect_col.append(n_k + 4 * j)
                j += 1
        layout = _Layout(
            tuple(tuple(s) for s in slots),
            tuple(rect_col),
            out.shape[-1],
            out.shape[-1] - 1 if scaled else None,
        )
        if self._layouts.setdefault(scaled, layout) != layout:
            raise AssertionError("kernel constant layout changed between traces")
        return out, layout

    def tests_per_tile(self, data: mjx.Data) -> jax.Array:
        """(B, C, tile rows, tile cols) int32: geoms each program tests (planes included), by
        the kernel's culling rule, in plain JAX (for statistics)."""
        sc = self.scene
        th, tw = self.tile
        rects = jax.vmap(self._rects)(data)  # (B, C, G, 4)
        col_lo = jnp.arange(self.n_tiles[1], dtype=jnp.float32) * tw
        row_lo = jnp.arange(self.n_tiles[0], dtype=jnp.float32) * th
        r = rects[:, :, None, None, :, :]  # (B, C, 1, 1, G, 4)
        seen = (
            (r[..., 0] <= col_lo[None, :, None] + (tw - 1))
            & (r[..., 1] >= col_lo[None, :, None])
            & (r[..., 2] <= row_lo[:, None, None] + (th - 1))
            & (r[..., 3] >= row_lo[:, None, None])
        )
        planes = np.asarray([t == PLANE for t in sc.geom_type])
        seen = seen | planes if self.cull else jnp.ones_like(seen)
        return jnp.sum(seen, axis=-1, dtype=jnp.int32)

    # ---- the kernel -----------------------------------------------------------------------------

    def _kernel(self, layout: _Layout, k_ref, rx_ref, ry_ref, o_ref):
        """One (tile col, tile row, env*camera) program: keys of its TH x TW pixels."""
        sc = self.scene
        th, tw = self.tile
        col_lo = (pl.program_id(0) * tw).astype(jnp.float32)
        row_lo = (pl.program_id(1) * th).astype(jnp.float32)
        col_hi, row_hi = col_lo + float(tw - 1), row_lo + float(th - 1)
        # Every tile test first: its scalar loads are independent and issue together, before
        # the chain of branches.
        seen = {}
        for g, c in enumerate(layout.rect_col):
            if c is not None and self.cull:
                seen[g] = (
                    (k_ref[c] <= col_hi)
                    & (k_ref[c + 1] >= col_lo)
                    & (k_ref[c + 2] <= row_hi)
                    & (k_ref[c + 3] >= row_lo)
                )
        x, y = rx_ref[...], ry_ref[...]  # (TH, TW) camera-frame rays, z = -1
        if layout.scale_col is not None:  # this env's field of view
            x, y = x * k_ref[layout.scale_col], y * k_ref[layout.scale_col]
        best = jnp.full((th, tw), KEY_MISS, jnp.int32)
        for g, (gtype, size) in enumerate(zip(sc.geom_type, sc.geom_size, strict=True)):

            def test(best, g=g, gtype=gtype, size=size):
                q = [k_ref[i] for i in layout.slots[g]]  # scalar loads, inside the branch
                return jnp.minimum(best, _geom_key(sc, g, gtype, size, q, x, y))

            if g in seen:
                best = jax.lax.cond(seen[g], test, lambda b: b, best)
            else:
                best = test(best)
        o_ref[...] = best

    def keys(self, data: mjx.Data, look: render.Look | None = None) -> jax.Array:
        """(B, C, H, W) int32 keys: `render`'s uint32 packed key ^ 2**31 (a miss: KEY_MISS)."""
        sc = self.scene
        k, layout = self.constants(data, look)  # (B, C, n_cols)
        n_b, n_c = k.shape[0], k.shape[1]
        n_ty, n_tx = self.n_tiles
        th, tw = self.tile
        interpret = self.interpret
        if interpret is None:
            interpret = jax.default_backend() != "gpu"
        call = pl.pallas_call(
            functools.partial(self._kernel, layout),
            out_shape=jax.ShapeDtypeStruct((n_b * n_c, n_ty * th, n_tx * tw), jnp.int32),
            grid=(n_tx, n_ty, n_b * n_c),
            in_specs=[
                pl.BlockSpec((None, k.shape[-1]), lambda tx, ty, bc: (bc, 0)),
                pl.BlockSpec((None, th, tw), lambda tx, ty, bc: (jax.lax.rem(bc, n_c), ty, tx)),
                pl.BlockSpec((None, th, tw), lambda tx, ty, bc: (jax.lax.rem(bc, n_c), ty, tx)),
            ],
            out_specs=pl.BlockSpec((None, th, tw), lambda tx, ty, bc: (bc, ty, tx)),
            compiler_params=pltriton.CompilerParams(num_warps=self.num_warps, num_stages=1),
            interpret=interpret,
            name="mjx_reach_raycast",
        )
        out = call(k.reshape(n_b * n_c, -1), self._ray_x, self._ray_y)
        return out[:, : sc.height, : sc.width].reshape(n_b, n_c, sc.height, sc.width)

    def __call__(self, data: mjx.Data, look: render.Look | None = None) -> Frames:
        """Frames of a batch; `look`: the envs' `render.Look` (leading axis B), None: the
        scene's."""
        key = jax.lax.bitcast_convert_type(self.keys(data, look) ^ _SIGN, jnp.uint32)
        if look is None:
            return render.decode_keys(self.scene, key)
        return jax.vmap(functools.partial(render.decode_keys, self.scene))(key, look)


def _geom_key(scene: Scene, g: int, gtype: int, size, q, x, y) -> jax.Array:
    """int32 key of geom g over a tile (KEY_MISS where it is not hit): `render.render`'s
    per-geom step, the same closed-form tests, with the key's order moved onto int32."""
    low, base, shift = render.key_layout(scene)
    if gtype == SPHERE:
        t, hit, lam = render_hits.hit_sphere(x, y, q)
    else:
        # Ray direction in the geom frame: M @ (x, y, -1).
        dx = q[0] * x + q[1] * y - q[2]
        dy = q[3] * x + q[4] * y - q[5]
        dz = q[6] * x + q[7] * y - q[8]
        t, hit, lam = render_hits.GEOM_FRAME_TESTS[gtype](dx, dy, dz, q[9:], size)
    lam_q = (jnp.clip(lam, 0.0, 1.0) * float((1 << LAM_BITS) - 1) + 0.5).astype(jnp.int32)
    # For a valid t (znear < t < zfar) the difference is >= 0, so the arithmetic shift is the
    # logical one of the uint32 key; invalid t are dropped below.
    t_bits = (jax.lax.bitcast_convert_type(t, jnp.int32) - base) >> shift
    key = ((t_bits << low) | (lam_q << scene.id_bits) | g) ^ _SIGN
    valid = hit & (t > scene.znear) & (t < scene.zfar)
    return jnp.where(valid, key, KEY_MISS)


def make_renderer(
    mj_model: mujoco.MjModel,
    width: int,
    height: int,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    **options,
) -> Callable[..., Frames]:
    """`renderers.make_batch_renderer(..., backend="pallas")`; `options`: see `PallasRenderer`."""
    return PallasRenderer(mj_model, width, height, cameras, **options)
