"""The detector pipelines' observations (paper: first and second pipelines), as an env wrapper.

`DetectorObsEnv` wraps a `VecReachEnv` and runs the frozen MobileNet-SSD-lite detector
(`mjx_reach.detector`) on the front camera inside the same jitted step, adding one observation
entry:

- `boxes` (mode "boxes", 5 values): every `DETECT_EVERY` control steps of an episode (from its
  first state on), when both the head and the ball are found, the distance between their box
  centres divided by the image size is pushed into a 5-deep FIFO (newest last). Nothing is pushed
  when either is missing. A new episode's FIFO starts filled with its first measurement (as
  frame stacking repeats the first frame), or zeros when that first detection misses.
- `offsets` (mode "offset", 10 values; not the paper's): the same FIFO of the signed offset
  (dx, dy) from the head's box centre to the ball's, divided by the image size (x right, y down),
  so the agent sees in which direction the ball lies in the image, not only how far.
- `ball_px` (mode "pixel", 2 values): the ball's box centre (x, y) / image size, found on the
  first frame of each episode and held for the whole episode. When the ball's best box scores
  below the threshold it is used all the same: the policy gets the detector's best guess.

Without a detector (`trained=None`, `TrainConfig.true_boxes`) the boxes are the true ones: those
the detector is trained to find (`detector.boxes.boxes_from_segmentation` of the front camera's
geom-id segmentation, an object with fewer than `DataConfig.min_pixels` visible pixels missing),
drawn by a front-camera render of their own (the inner env then renders nothing). It is a
diagnostic, privileged as the `state` pipeline is: whatever it lifts, the detector holds back.

The observation entry is the wrapper's only memory: the next step reads the FIFO (or the held
ball position) back from `state.obs`. The detector's parameters are closed over: frozen constants
of the compiled step.
"""

from __future__ import annotations

from typing import Literal

import chex
import jax
import jax.numpy as jnp

from mjx_reach import renderers
from mjx_reach.detector.boxes import boxes_from_segmentation, corners_to_center
from mjx_reach.detector.config import BALL_GEOM, HEAD_GEOMS, DataConfig
from mjx_reach.detector.model import Detector, make_detect
from mjx_reach.env import CAMERAS, DETECTOR_CAMERA, ReachEnv, State
from mjx_reach.sharding import per_env_shard
from mjx_reach.vec_env import VecReachEnv

Mode = Literal["boxes", "offset", "pixel"]

DETECT_EVERY = 5
"""Control steps between two detections of the boxes pipeline (the paper's 5)."""
HISTORY = 5
"""Depth of the boxes pipelines' FIFO (of distances or offsets)."""
OBS_KEY = {"boxes": "boxes", "offset": "offsets", "pixel": "ball_px"}
"""Observation entry each mode adds."""
HEAD, BALL = 0, 1
"""Class slots of `model.Detections` (classes 1 and 2)."""
_FRONT = CAMERAS.index(DETECTOR_CAMERA)


def push_readings(
    history: jax.Array, reading: jax.Array, push: jax.Array, new_episode: jax.Array
) -> jax.Array:
    """The boxes FIFO after one step, per env.

    Args:
      history: (E, HISTORY * W) readings of W values, newest last.
      reading: (E, W) this step's measurement; push: (E,) bool, it is valid and due.
      new_episode: (E,) bool, this state starts an episode: the FIFO restarts, filled with the
        measurement if pushed, else zeros.
    """
    # Checked at trace time: a mismatch would broadcast silently in the `where`s below.
    chex.assert_rank(reading, 2)
    chex.assert_shape(history, (reading.shape[0], HISTORY * reading.shape[1]))
    chex.assert_equal_shape([push, new_episode])
    chex.assert_shape(push, reading.shape[:1])
    width = reading.shape[1]
    shifted = jnp.concatenate([history[:, width:], reading], axis=1)
    stepped = jnp.where(push[:, None], shifted, history)
    first = jnp.tile(jnp.where(push[:, None], reading, 0.0), (1, HISTORY))
    return jnp.where(new_episode[:, None], first, stepped)


def obs_size(mode: Mode) -> int:
    """Values of the added observation entry: 5 distances, 5 offsets (dx, dy) or the ball's
    (x, y)."""
    return {"boxes": HISTORY, "offset": 2 * HISTORY, "pixel": 2}[mode]


class DetectorObsEnv:
    """A `VecReachEnv` whose observations also hold the detector's `boxes`, `offsets` or
    `ball_px`.

    Same interface as `VecReachEnv` (`env`, `num_envs`, `reset`, `step`), so training, demos and
    evaluation take either. With a detector the inner env must render (the detector reads its
    front camera); without one (`trained=None`: the true boxes) it need not.
    """

    def __init__(self, vec: VecReachEnv, mode: Mode, trained: Detector | None):
        if mode not in OBS_KEY:
            raise ValueError(f"mode must be one of {sorted(OBS_KEY)}, got {mode!r}")
        cfg = vec.env.config
        self.vec = vec
        self.mode = mode
        self.key = OBS_KEY[mode]
        if trained is None:
            if vec.env.randomizer is not None:
                raise ValueError(
                    "the true boxes are drawn from the scene's own cameras: turn the frames' "
                    "randomisation (EnvConfig.randomize) off"
                )
            m = vec.env.mj_model
            self._class_ids = (tuple(m.geom(g).id for g in HEAD_GEOMS), (m.geom(BALL_GEOM).id,))
            size = cfg.image_size
            render = renderers.make_batch_renderer(
                m, size, size, vec.num_envs, cfg.render_backend, (DETECTOR_CAMERA,)
            )
            # As `VecReachEnv` renders: per device shard, but Warp is built for all envs at once.
            self._render_seg = render if cfg.render_backend == "warp" else per_env_shard(render)
            self._locate = self._true_boxes
            return
        if not cfg.render:
            raise ValueError("the detector pipelines need a rendering env (EnvConfig(render=True))")
        if trained.model.image_size != cfg.image_size:
            raise ValueError(
                f"the detector was trained on {trained.model.image_size}px frames, the env "
                f"renders {cfg.image_size}px; train one for this size"
            )
        self._params = trained.params
        self._detect = make_detect(trained.model, trained.inference)
        self._locate = self._detected_boxes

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
        if self.mode == "pixel":
            due = new_episode
        else:
            due = state.info["step"] % DETECT_EVERY == 0
        # Detect only on steps where some env needs it (the pixel mode: episode starts only).
        found, centres = jax.lax.cond(jnp.any(due), self._locate, self._skip, state)
        if self.mode == "pixel":  # the episode's first frame decides, found or not
            current = jnp.where(due[:, None], centres[:, BALL], previous)
        else:
            both = found[:, HEAD] & found[:, BALL]
            offset = centres[:, BALL] - centres[:, HEAD]  # (E, 2)
            if self.mode == "boxes":
                reading = jnp.linalg.norm(offset, axis=-1, keepdims=True)
            else:
                reading = offset
            current = push_readings(previous, reading, due & both, new_episode)
        return state.replace(obs={**state.obs, self.key: current})

    def _detected_boxes(self, state: State) -> tuple[jax.Array, jax.Array]:
        """found (E, 2) bool and the best boxes' centres (E, 2, 2) in [0, 1] (head, ball)."""
        det = self._detect(self._params, state.obs["pixels"][:, _FRONT])
        return det.found, corners_to_center(det.best_box)[..., :2]

    def _true_boxes(self, state: State) -> tuple[jax.Array, jax.Array]:
        """`_detected_boxes` of the front camera's segmentation instead of a detector."""
        seg = self._render_seg(state.data).seg[:, 0]  # (E, H, W)
        boxes, valid, _ = jax.vmap(
            lambda s: boxes_from_segmentation(s, self._class_ids, DataConfig().min_pixels)
        )(seg)
        return valid > 0, corners_to_center(boxes)[..., :2]

    def _skip(self, state: State) -> tuple[jax.Array, jax.Array]:
        shape = jax.eval_shape(self._locate, state)
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shape)
