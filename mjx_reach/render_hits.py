"""The closed-form ray-primitive hit tests of the ray casters (`render.py`, `render_pallas.py`).

Each test takes one pixel's ray direction and a geom's packed constants (`render.geom_coefs`) and
returns `(t, hit, lambert)`: the ray parameter of the nearest hit (MuJoCo's planar depth), whether
the ray hits at all, and the unnormalised Lambert term `n . l`. The sphere is tested in the
camera frame (the ray's camera z is the constant -1, so `(x, y)` is the direction); every other
type in its own frame, after the rotation by `M = R_geom^T R_cam` (`d = M (x, y, -1)`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco

PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
SUPPORTED_TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)


def hit_sphere(x, y, q):
    """Sphere in the camera frame. q: c_x, c_y, -c_z, |c|^2 - r^2, l_x/r, l_y/r, -l_z/r, c.l/r."""
    cx, cy, mcz, cc, lx, ly, mlz, cl = q
    dd = x * x + y * y + 1.0  # |d|^2
    b = cx * x + cy * y + mcz  # d . c
    disc = b * b - dd * cc
    t = (b - jnp.sqrt(jnp.maximum(disc, 0.0))) / dd
    lam = t * (lx * x + ly * y + mlz) - cl  # n . l with n = (t d - c) / r
    return t, disc >= 0.0, lam


def hit_plane(dx, dy, dz, q, size):
    """Plane z = 0 of the geom frame, finite where size > 0, seen from both sides (as MuJoCo's
    OpenGL renderer draws it; its ray rule `mj_ray` only sees the +z side). q: o, l_z."""
    ox, oy, oz, lz = q
    t = -oz / dz
    hit = t > 0.0
    if size[0] > 0:
        hit &= jnp.abs(ox + t * dx) <= size[0]
    if size[1] > 0:
        hit &= jnp.abs(oy + t * dy) <= size[1]
    return t, hit, jnp.where(dz < 0.0, lz, -lz)  # the side facing the camera is lit


def _slab(d, k_lo, k_hi):
    """Entry and exit t of the slab lo <= o + t d <= hi, given k_lo = lo - o, k_hi = hi - o."""
    inv = 1.0 / d
    ta, tb = k_lo * inv, k_hi * inv
    return jnp.minimum(ta, tb), jnp.maximum(ta, tb)


def hit_box(dx, dy, dz, q, size):
    """Box of half-sizes `size` centred in the geom frame. q: -s - o (3), s - o (3), l (3)."""
    nx, fx = _slab(dx, q[0], q[3])
    ny, fy = _slab(dy, q[1], q[4])
    nz, fz = _slab(dz, q[2], q[5])
    lx, ly, lz = q[6:9]
    t = jnp.maximum(jnp.maximum(nx, ny), nz)
    t_out = jnp.minimum(jnp.minimum(fx, fy), fz)
    # The entry face is the slab entered last; its outward normal is -sign(d) along that axis.
    lam = jnp.where(
        nx >= jnp.maximum(ny, nz),
        jnp.where(dx < 0, lx, -lx),
        jnp.where(ny >= nz, jnp.where(dy < 0, ly, -ly), jnp.where(dz < 0, lz, -lz)),
    )
    return t, t <= t_out, lam


def hit_capsule(dx, dy, dz, q, size):
    """Capsule of radius size[0], half-length size[1] along z. q: o (3), l / r (3), c_cyl."""
    ox, oy, oz, lx, ly, lz, c_cyl = q
    h = size[1]
    # Infinite cylinder x^2 + y^2 = r^2: missing it means missing the capsule.
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    disc = b * b - a * c_cyl
    t_cyl = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    z = oz + t_cyl * dz
    # The first hit is on the sphere of radius r centred on the axis at zc = clip(z): past an end
    # of the side it is that end's cap; on the side it touches the ray at the cylinder hit too
    # (the sphere lies inside the cylinder), so one formula serves both and t_cyl has one use.
    zc = jnp.clip(z, -h, h)
    ocz = oz - zc
    bs = b + ocz * dz
    dd = a + dz * dz
    disc_s = bs * bs - dd * (c_cyl + ocz * ocz)
    t = (-bs - jnp.sqrt(jnp.maximum(disc_s, 0.0))) / dd
    hit = (disc >= 0.0) & (disc_s >= 0.0)
    # n = (p - (0, 0, zc)) / r at p = o + t d.
    lam = (ox + t * dx) * lx + (oy + t * dy) * ly + (ocz + t * dz) * lz
    return t, hit, lam


def hit_cylinder(dx, dy, dz, q, size):
    """Cylinder of radius size[0], half-height size[1] along z.

    q: o_x, o_y, l_x / r, l_y / r, l_z, c_cyl, -h - o_z, h - o_z.
    """
    ox, oy, lx, ly, lz, c_cyl, k_lo, k_hi = q
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    disc = b * b - a * c_cyl
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t_in, t_out = (-b - sq) / a, (-b + sq) / a
    s_in, s_out = _slab(dz, k_lo, k_hi)
    t = jnp.maximum(t_in, s_in)
    hit = (disc >= 0.0) & (t <= jnp.minimum(t_out, s_out))
    lam_side = (ox + t * dx) * lx + (oy + t * dy) * ly
    lam = jnp.where(t_in >= s_in, lam_side, jnp.where(dz < 0, lz, -lz))
    return t, hit, lam


def hit_ellipsoid(dx, dy, dz, q, size):
    """Ellipsoid as a unit sphere in coordinates scaled by 1 / size (folded into M and o).

    q: o' (3), l / size (3), |o'|^2 - 1.
    """
    ox, oy, oz, lx, ly, lz, c = q
    dd = dx * dx + dy * dy + dz * dz
    b = ox * dx + oy * dy + oz * dz
    disc = b * b - dd * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / dd
    px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
    # The normal is along p' / size.
    nx, ny, nz = px / size[0], py / size[1], pz / size[2]
    lam = (px * lx + py * ly + pz * lz) * jax.lax.rsqrt(nx * nx + ny * ny + nz * nz)
    return t, disc >= 0.0, lam


GEOM_FRAME_TESTS = {
    PLANE: hit_plane,
    BOX: hit_box,
    CAPSULE: hit_capsule,
    CYLINDER: hit_cylinder,
    ELLIPSOID: hit_ellipsoid,
}
"""Hit test of every type but the sphere (`hit_sphere`, in the camera frame), in the geom frame:
`(dx, dy, dz, q, size) -> (t, hit, lambert)` with the ray direction `d` and the geom's packed
constants `q` after M's 9 (`geom_coefs`). The contract between this caster and the Pallas one."""
