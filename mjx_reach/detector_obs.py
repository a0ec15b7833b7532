"""The detector pipelines' observations (paper: first and second pipelines), as an env wrapper.

`DetectorObsEnv` wraps a rendering `VecReachEnv` and runs the frozen MobileNet-SSD-lite
detector (`mjx_reach.detector`) on the front camera inside the same jitted step, adding one
observation entry:

- `boxes` (mode "boxes", 5 values): every `DETECT_EVERY` control steps of an episode (from its
  first state on), when both the head and the ball are found, the distance between their box
  centres divided by the image size is pushed into a 5-deep FIFO (newest last). Nothing is pushed
  when either is missing. A new episode's FIFO starts filled with its first measurement (as
  frame stacking repeats the first frame), or zeros when that first detection misses.
- `ball_px` (mode "pixel", 2 values): the ball's box centre (x, y) / image size, found on the
  first frame of each episode and held for the whole episode. When the ball's best box scores
  below the threshold it is used all the same: the policy gets the detector's best guess.

The observation entry is the wrapper's only memory: the next step reads the FIFO (or the held
ball position) back from `state.obs`. The detector's parameters are closed over: frozen constants
of the compiled step.
"""

from __future__ import annotations

from typing import Literal

import chex
import jax
import jax.numpy as jnp

from mjx_reach.detector.boxes import corners_to_center
from mjx_reach.detector.model import Detector, make_detect
from mjx_reach.env import CAMERAS, DETECTOR_CAMERA, ReachEnv, State
from mjx_reach.vec_env import VecReachEnv

DETECT_EVERY = 5
"""Control steps between two detections of the boxes pipeline (the paper's 5)."""
HISTORY = 5
"""Depth of the boxes pipeline's distance FIFO."""
OBS_KEY = {"boxes": "boxes", "pixel": "ball_px"}
"""Observation entry each mode adds."""
HEAD, BALL = 0, 1
"""Class slots of `model.Detections` (classes 1 and 2)."""
_FRONT = CAMERAS.index(DETECTOR_CAMERA)


def push_distances(
    history: jax.Array, distance: jax.Array, push: jax.Array, new_episode: jax.Array
) -> jax.Array:
    """The boxes FIFO after one step, per env.

    Args:
      history: (E, HISTORY) distances, newest last.
      distance: (E,) this step's measurement; push: (E,) bool, it is valid and due.
      new_episode: (E,) bool, this state starts an episode: the FIFO restarts, filled with the
        measurement if pushed, else zeros.
    """
    # Checked at trace time: a mismatch would broadcast silently in the `where`s below.
    chex.assert_shape(history, (distance.shape[0], HISTORY))
    chex.assert_equal_shape([distance, push, new_episode])
    shifted = jnp.concatenate([history[:, 1:], distance[:, None]], axis=1)
    stepped = jnp.where(push[:, None], shifted, history)
    first = jnp.broadcast_to(jnp.where(push, distance, 0.0)[:, None], history.shape)
    return jnp.where(new_episode[:, None], first, stepped)


def obs_size(mode: Literal["boxes", "pixel"]) -> int:
    """Values of the added observation entry: 5 distances or the ball's (x, y)."""
    return HISTORY if mode == "boxes" else 2


class DetectorObsEnv:
    """A `VecReachEnv` whose observations also hold the detector's `boxes` or `ball_px`.

    Same interface as `VecReachEnv` (`env`, `num_envs`, `reset`, `step`), so training, demos and
    evaluation take either. The inner env must render (the detector reads the front camera).
    """

    def __init__(self, vec: VecReachEnv, mode: Literal["boxes", "pixel"], trained: Detector):
        if mode not in OBS_KEY:
            raise ValueError(f"mode must be 'boxes' or 'pixel', got {mode!r}")
        if not vec.env.config.render:
            raise ValueError("the detector pipelines need a rendering env (EnvConfig(render=True))")
        if trained.model.image_size != vec.env.config.image_size:
            raise ValueError(
                f"the detector was trained on {trained.model.image_size}px frames, the env "
                f"renders {vec.env.config.image_size}px; train one for this size"
            )
        self.vec = vec
        self.mode = mode
        self.key = OBS_KEY[mode]
        self._params = trained.params
        self._detect = make_detect(trained.model, trained.inference)

    @property
    def env(self) -> ReachEnv:
        return self.vec.env

    @property
    def num_envs(self) -> int:
        return self.vec.num_envs

    def reset(self, key: jax.Array) -> State:
        """Reset all envs and detect on their first frames."""
        empty = jnp.zeros((self.num_envs, obs_size(self.mode)), jnp.float32)
        return self._observe(self.vec.reset(key), empty)

    def step(self, state: State, action: jax.Array) -> State:
        """Step the inner env, then update the detector observation of every env."""
        # The inner env rebuilds `obs` from its own fields, so the entry is re-added here.
        return self._observe(self.vec.step(state, action), state.obs[self.key])

    def _observe(self, state: State, previous: jax.Array) -> State:
        new_episode = state.info["reset_step"] > 0
        if self.mode == "boxes":
            due = state.info["step"] % DETECT_EVERY == 0
        else:
            due = new_episode
        # Detect only on steps where some env needs it (the pixel mode: episode starts only).
        found, value = jax.lax.cond(
            jnp.any(due), self._measure, self._skip, state.obs["pixels"][:, _FRONT]
        )
        if self.mode == "boxes":
            current = push_distances(previous, value, due & found, new_episode)
        else:  # the episode's first frame decides, found or not
            current = jnp.where(due[:, None], value, previous)
        return state.replace(obs={**state.obs, self.key: current})

    def _measure(self, frames: jax.Array) -> tuple[jax.Array, jax.Array]:
        det = self._detect(self._params, frames)
        centres = corners_to_center(det.best_box)[..., :2]  # (E, 2, 2) in [0, 1]
        if self.mode == "boxes":
            found = det.found[:, HEAD] & det.found[:, BALL]
            value = jnp.linalg.norm(centres[:, HEAD] - centres[:, BALL], axis=-1)
            return found, value
        return det.found[:, BALL], centres[:, BALL]

    def _skip(self, frames: jax.Array) -> tuple[jax.Array, jax.Array]:
        shape = jax.eval_shape(self._measure, frames)
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shape)
