"""What each training pipeline observes and how it encodes it (paper: "Pipeline", Fig. 7).

A pipeline names the observation fields the agent sees (and so the replay buffer stores), whether
the env must render, and the encoder module that turns those fields into features for SAC.
`state` is the paper's "cheating" baseline: joint angles + the privileged tip and ball positions
(its "ball's and agent's coordinates").
`image` is the third pipeline: both cameras stacked by channel into one (64, 64, 6) frame, 2 convs
and 2 dense layers, trained by the critic loss alone. `curl` is the fourth: a 2-conv + 1-dense
encoder to a 50-d latent trained by the critic loss and CURL's contrastive loss (`curl.py`). Both
pixel pipelines see the joint angles (after the encoder) but never the ball position, which only
enters the reward; their actors read a stop-gradient copy of the critic's encoder.
`boxes` and `pixel` are the first and second: a frozen detector on the front camera
(`detector_obs.py`) gives 5 head-ball box distances (every 5 steps) or the ball's pixel (x, y) at
episode start, concatenated with the joint angles into an MLP's input (11 or 8 values). The pixel
pipeline's demos sweep the ball's camera ray (`expert.ExpertConfig.aim`): its observation holds
the ray, not the depth. The boxes pipeline's distances do not fix the ray either, but its demos
sweep it too: measured, cloning them lifts it where the straight reach's demos lowered it.
Their critic reads the true state by default (`Pipeline.asymmetric_critic`), the actor still
what the paper's pipeline observes: measured, it lifts both (docs/RESULTS.md); `boxes` also
learns from 3-step returns by default (`Pipeline.n_step`).

Two are not the paper's, each one well-known change to one of its pipelines (docs/RESULTS.md):
`boxes-offset` is `boxes` with the signed head-to-ball offset (dx, dy) in place of the bare
distance (16 values): with the joints (which place the head in the image) it fixes the ball's
camera ray as `pixel`'s observation does, so its demos sweep that ray too. `image-aug` is
`image` trained on randomly shifted frames (DrQ's augmentation: pad by 4 px, crop back;
`curl.random_crop`), acting on the whole frames.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal

import flax.linen as nn

from mjx_reach import curl, networks


@dataclasses.dataclass(frozen=True)
class Pipeline:
    """One observation -> features route into SAC."""

    name: str
    obs_keys: tuple[str, ...]
    """Observation fields the agent reads and the replay buffer stores."""
    render: bool
    """Whether the env must render camera frames for this pipeline."""
    make_encoder: Callable[[], nn.Module | None]
    """Encoder of the obs dict into (B, F) features; None means SAC's flat concatenation."""
    share_encoder: bool = False
    """The actor reads a stop-gradient copy of the critic's encoder (pixel pipelines)."""
    contrastive: bool = False
    """The encoder also learns CURL's contrastive loss; the trainer then builds it from its
    `CurlConfig` (`make_encoder` gives the default one) and keeps a `curl.CurlState`."""
    detector_mode: str | None = None
    """`boxes` or `pixel`: the env is wrapped in `detector_obs.DetectorObsEnv` (needs a trained
    detector); None: no detector."""
    demo_aim: str = "ball"
    """Where the demonstrator aims (`expert.ExpertConfig.aim`): `ray` for the pipelines whose
    observation fixes the ball's camera ray but not its depth along it (`pixel`,
    `boxes-offset`), and for `boxes` (measured: docs/RESULTS.md)."""
    clone_demos: bool = False
    """Demos in their own buffer are cloned by default (`runs.sac_config`: `--bc-weight 10`):
    on where cloning was measured to lift the pipeline (docs/RESULTS.md: `state`, the detector
    pipelines); off for the frame pipelines, not measured there."""
    gpu_updates_per_step: int | None = None
    """Updates per env step of the GPU recipe (`runs.sac_config`) where the preset's 16 was
    measured to learn less; None: the preset's. `image` takes 4: with demos, one seed on an H100
    reached 89.6% at 2,000 episodes at 4 and 77.4% at 8; 3 seeds on an H200 reached 32.0%
    (27.1-38.8) at 3,000 at 16 (docs/RESULTS.md)."""
    asymmetric_critic: bool = False
    """The critic reads the true state by default (`TrainConfig.asymmetric_critic`; the CLI's
    `--asymmetric-critic False` gives the paper's critic, which reads what the actor observes):
    on where it was measured to lift the pipeline. For `boxes` and `pixel` on one H200, 3 seeds
    at 3,000 episodes: 12.3% -> 37.4% and 68.5% -> 85.5% without demos, 17.9% -> 50.4% and
    98.2% -> 99.4% with them (docs/TABLE1.md). Not measured for `boxes-offset`."""
    n_step: int = 1
    """Rewards summed before the critic target bootstraps by default (`SACConfig.n_step`; the
    CLI's `--n-step` overrides it): 3 for `boxes`, which it took from 37.4% to 47.3% at 3,000
    episodes (one H200, 3 seeds each, every seed above every one-step seed; with demos 50.4% to
    55.7%: docs/TABLE1.md). A bare distance says how far the head is from the ball, not which
    way; a longer return carries the reward further back. Not measured for the other detector
    pipelines; on `state` 3 and 5 were no faster (docs/RESULTS.md)."""
    shift: int = 0
    """DrQ's random shift (Kostrikov, Yarats, Fergus 2020): every replay batch's frames (obs
    and next obs, each its own offset) are edge-padded by `shift` px and cropped back to their
    size (`curl.shift_update`); acting reads the whole frames, the crops' centre view. 0: none."""


def make_image_encoder() -> networks.PixelStateEncoder:
    """The paper's raw-image network: 2 convs, then 2 dense layers; joints concatenated after.

    The paper gives the layer count and the (64, 64, 6) input, not the sizes (its output is
    3000-d): 32-channel 3x3 convs of stride 2 (64 -> 31 -> 15 px), a 256 ReLU layer, and a 50-d
    output with LayerNorm + tanh (the pixel-SAC feature head) are assumed.
    """
    return networks.PixelStateEncoder(
        pixel_encoder=networks.ConvEncoder(
            filters=(32, 32), strides=(2, 2), hidden_sizes=(256,), features=50
        ),
        keys=("joints",),
    )


def detector_pipeline(
    name: str, mode: str, key: str, asymmetric_critic: bool, n_step: int = 1
) -> Pipeline:
    """A detector pipeline: the joint angles and the detector's `key` entry, concatenated; its
    demos sweep the ball's camera ray and are cloned."""
    keys = ("joints", key)
    return Pipeline(
        name=name,
        obs_keys=keys,
        render=True,
        make_encoder=lambda: networks.ConcatEncoder(keys=keys),
        detector_mode=mode,
        demo_aim="ray",
        clone_demos=True,
        asymmetric_critic=asymmetric_critic,
        n_step=n_step,
    )


IMAGE = Pipeline(
    name="image",
    obs_keys=("joints", "pixels"),
    render=True,
    make_encoder=make_image_encoder,
    share_encoder=True,
    gpu_updates_per_step=4,
)

PIPELINES: dict[str, Pipeline] = {
    "state": Pipeline(
        name="state",
        obs_keys=networks.STATE_KEYS,
        render=False,
        make_encoder=lambda: networks.ConcatEncoder(keys=networks.STATE_KEYS),
        clone_demos=True,
    ),
    "image": IMAGE,
    # DrQ's +-4 px; the shift lets it learn at the preset's 16 updates per env step (99.7%).
    "image-aug": dataclasses.replace(IMAGE, name="image-aug", shift=4, gpu_updates_per_step=None),
    "curl": Pipeline(
        name="curl",
        obs_keys=("joints", "pixels"),
        render=True,
        make_encoder=curl.make_encoder,
        share_encoder=True,
        contrastive=True,
    ),
    "boxes": detector_pipeline("boxes", "boxes", "boxes", asymmetric_critic=True, n_step=3),
    "boxes-offset": detector_pipeline("boxes-offset", "offset", "offsets", asymmetric_critic=False),
    "pixel": detector_pipeline("pixel", "pixel", "ball_px", asymmetric_critic=True),
}


PipelineName = Literal[tuple(PIPELINES)]  # type: ignore[valid-type]
"""The name of a pipeline of `PIPELINES`, as a type: `train.py --pipeline` lists them as choices."""


def get_pipeline(name: str) -> Pipeline:
    """The pipeline called `name`, or a ValueError listing the known ones."""
    if name not in PIPELINES:
        raise ValueError(f"unknown pipeline {name!r}; choose one of {sorted(PIPELINES)}")
    return PIPELINES[name]
