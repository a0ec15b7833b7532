"""`make_batch_renderer`: one call for every camera backend, above the backends themselves.

"jax" is the pure-JAX caster of `render.py`, "pallas" the same caster as one fused Pallas kernel
(`render_pallas.py`), "warp" MJX's Warp batch renderer (`render_warp.py`); all three give the
same `render.Frames` layout. The JAX and Pallas casters also take a per-env `render.Look`
(colours, light, fields of view: domain randomisation); Warp does not.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import mujoco
from mujoco import mjx

from mjx_reach import render, render_pallas, render_warp


def make_batch_renderer(
    mj_model: mujoco.MjModel,
    width: int,
    height: int,
    batch_size: int,
    backend: str = "jax",
    cameras: Sequence[str] = render.DEFAULT_CAMERAS,
) -> Callable[..., render.Frames]:
    """A renderer for a batch of `batch_size` envs' `mjx.Data` (leading axis B).

    Args:
      mj_model: the MuJoCo model.
      width, height: image size in pixels.
      batch_size: B. "jax" and "pallas" work for any B; "warp" is built for exactly B worlds.
      backend: "jax" (`jax.vmap(render)`, this module's caster), "pallas" (the same caster as
        one fused Pallas kernel with per-tile geom culling, `mjx_reach.render_pallas`: Triton on
        a GPU, Pallas's interpreter elsewhere, which is slow and meant for tests) or "warp"
        (MJX's Warp batch renderer, needs `warp-lang`).
      cameras: camera names, in output order.

    Returns:
      `fn(data, look=None) -> Frames` with rgb (B, C, H, W, 3) uint8, depth (B, C, H, W)
      float32 and seg (B, C, H, W) int32, for batched JAX-impl `mjx.Data` (poses up to date)
      and, for "jax" and "pallas", the envs' `render.Look` (leading axis B; None: the scene's
      own). Not jitted: call it inside your jitted step, or wrap it in `jax.jit`.
    """
    if backend == "jax":
        scene = render.make_scene(mj_model, width, height, cameras)

        def fn(data: mjx.Data, look: render.Look | None = None) -> render.Frames:
            if look is None:
                return jax.vmap(lambda d: render.render(scene, d))(data)
            return jax.vmap(lambda d, lk: render.render(scene, d, lk))(data, look)

        return fn
    if backend == "pallas":
        return render_pallas.make_renderer(mj_model, width, height, cameras)
    if backend == "warp":
        return render_warp.make_renderer(mj_model, width, height, batch_size, cameras)
    raise ValueError(f"backend must be 'jax', 'pallas' or 'warp', got {backend!r}")
