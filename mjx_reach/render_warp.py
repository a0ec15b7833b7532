"""MJX's Warp batch renderer (`mjx.render_with_segmentation`) behind the `Frames` layout of
`render.py`: same camera and row order, depth where a geom is hit, geom ids as segmentation.
Needs `warp-lang` (`pip install -e ".[warp]"`); imported lazily so the package works without.

Warp bakes the model's colours, lights and fields of view into its render context, so it takes
no per-env `render.Look`: of domain randomisation (`mjx_reach.randomize`) it renders the camera
pose jitter (the poses it reads from `data`), the distractor ball (a geom of the model, placed in
`data`) and the image post-process (applied to its frames), and refuses the rest.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
from mujoco.mjx._src import math as mjx_math

from mjx_reach import render

_WARP_CONTEXTS: list = []


def make_renderer(
    m: mujoco.MjModel, width: int, height: int, batch_size: int, cameras: Sequence[str]
) -> Callable[..., render.Frames]:
    """MJX's Warp batch renderer, converted to `Frames` (same camera and row order, depth, ids)."""
    try:
        import mujoco.mjx.warp as mjxw
        import warp  # noqa: F401
    except ImportError as e:
        raise ImportError('backend="warp" needs warp-lang: pip install -e ".[warp]"') from e
    if not mjxw.WARP_INSTALLED:
        raise ImportError('backend="warp" needs a working warp-lang: pip install -e ".[warp]"')

    scene = render.make_scene(m, width, height, cameras)
    m_warp = mjx.put_model(m, impl="warp")
    rc = mjx.create_render_context(
        m,
        nworld=batch_size,
        cam_res=(width, height),
        render_rgb=True,
        render_depth=True,
        render_seg=True,
        use_textures=False,
        use_shadows=False,
        enabled_geom_groups=list(render.VISIBLE_GROUPS),
        cam_active=list(cameras),
        background_color=(*render.BACKGROUND, 1.0),
    )
    ctx = rc.pytree()
    n_pix = width * height
    rgb_adr = [int(a) for a in rc.rgb_adr.numpy()]
    depth_adr = [int(a) for a in rc.depth_adr.numpy()]
    seg_adr = [int(a) for a in rc.seg_adr.numpy()]

    # Warp Data for B worlds; only the poses read by the renderer are replaced at each call.
    # Lights on the world body are static, so their world pose comes from one mj_forward.
    mj_data = mujoco.MjData(m)
    mujoco.mj_forward(m, mj_data)
    template = jax.vmap(lambda _: mjx.make_data(m, impl="warp"))(jnp.arange(batch_size))
    template = template.tree_replace(
        {
            "_impl.light_xpos": jnp.broadcast_to(
                jnp.asarray(mj_data.light_xpos, jnp.float32), template._impl.light_xpos.shape
            ),
            "_impl.light_xdir": jnp.broadcast_to(
                jnp.asarray(mj_data.light_xdir, jnp.float32), template._impl.light_xdir.shape
            ),
        }
    )

    # mujoco-mjx 4.1's Warp renderer reads geom orientations as quaternions (`_impl.geom_xquat`),
    # 3.17's as matrices (`geom_xmat`). MuJoCo's own rule gives the quaternion exactly: the
    # body's orientation times the geom's local one.
    geom_quat = jnp.asarray(m.geom_quat, jnp.float32)
    geom_body = jnp.asarray(m.geom_bodyid)
    reads_quat = hasattr(template._impl, "geom_xquat")

    def fn(data: mjx.Data, look: render.Look | None = None) -> render.Frames:
        if look is not None:
            raise NotImplementedError(
                'backend="warp" renders the model\'s own colours, light and fields of view: it '
                'takes no per-env render.Look; use backend="jax" or "pallas" to vary them'
            )
        d = template.replace(
            geom_xpos=data.geom_xpos,
            geom_xmat=data.geom_xmat,
            cam_xpos=data.cam_xpos,
            cam_xmat=data.cam_xmat,
        )
        if reads_quat:
            body_quat = data.xquat[:, geom_body]  # (B, ngeom, 4)
            local = jnp.broadcast_to(geom_quat, body_quat.shape)
            xquat = jax.vmap(jax.vmap(mjx_math.quat_mul))(body_quat, local)
            d = d.tree_replace({"_impl.geom_xquat": xquat})
        d = mjx.refit_bvh(m_warp, d, ctx)
        rgb_p, depth_p, seg_p, _ = mjx.render_with_segmentation(m_warp, d, ctx)

        def take(x, adr):  # (B, n_total, ...) -> (B, H, W, ...) for one camera
            x = jax.lax.slice_in_dim(x, adr, adr + n_pix, axis=1)
            return x.reshape((x.shape[0], height, width) + x.shape[2:])

        rgb, depth, seg = [], [], []
        for c in range(len(cameras)):
            packed = take(rgb_p, rgb_adr[c])  # uint32: r in bits 16-23, g 8-15, b 0-7
            rgb.append(
                jnp.stack([(packed >> s) & 0xFF for s in (16, 8, 0)], axis=-1).astype(jnp.uint8)
            )
            seg_c = take(seg_p, seg_adr[c])[..., 0].astype(jnp.int32)
            seg.append(seg_c)
            depth.append(jnp.where(seg_c >= 0, take(depth_p, depth_adr[c]), scene.zfar))
        return render.Frames(
            rgb=jnp.stack(rgb, axis=1), depth=jnp.stack(depth, axis=1), seg=jnp.stack(seg, axis=1)
        )

    # Warp frees a context's buffers when the Python object dies, even while an asynchronously
    # dispatched render still needs them: keep every context for the life of the process.
    _WARP_CONTEXTS.append(rc)
    return fn
