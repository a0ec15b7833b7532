"""`make_batch_renderer`: one call for every camera backend, above the backends themselves.

"jax" is the pure-JAX caster of `render.py`, "pallas" the same caster as one fused Pallas kernel
(`render_pallas.py`), "warp" MJX's Warp batch renderer (`render_warp.py`); all three give the
same `render.Frames` layout.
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
) -> Callable[[mjx.Data], render.Frames]:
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
      `fn(data) -> Frames` with rgb (B, C, H, W, 3) uint8, depth (B, C, H, W) float32 and
      seg (B, C, H, W) int32, for batched JAX-impl `mjx.Data` (poses up to date). Not jitted:
      call it inside your jitted step, or wrap it in `jax.jit`.
    """
    if backend == "jax":
        scene = render.make_scene(mj_model, width, height, cameras)
        return jax.vmap(lambda d: render.render(scene, d))
    if backend == "pallas":
        return render_pallas.make_renderer(mj_model, width, height, cameras)
    if backend == "warp":
        return render_warp.make_renderer(mj_model, width, height, batch_size, cameras)
    raise ValueError(f"backend must be 'jax', 'pallas' or 'warp', got {backend!r}")
