"""The detector's settings, nested by who reads them: the network and its boxes (`ModelConfig`),
the fit (`FitConfig`), inference (`InferenceConfig`) and the simulated data (`DataConfig`).

A saved detector stores its model and inference parts (`saved.py`): what the env loop needs to
run it. All four are frozen, so any of them can be a static argument of a jitted function.
"""

from __future__ import annotations

import dataclasses

from mjx_reach.env import ARM_JOINTS

NUM_CLASSES = 3
"""0 background, 1 head, 2 ball."""
CLASS_NAMES = ("background", "head", "ball")
HEAD_GEOMS = ("head", "finger_left", "finger_right")
"""Geoms whose pixels form the head's box (the union of their extents)."""
BALL_GEOM = "ball"
MAX_OBJECTS = 2
"""Ground-truth slots per frame: slot 0 the head, slot 1 the ball (each with a validity flag)."""
FEATURE_STRIDES = (2, 4, 8)
"""Strides of the feature maps the predictors read (32x32, 16x16, 8x8 for 64x64 frames)."""


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The network and its default boxes: what a saved detector's parameters were built for."""

    image_size: int = 64
    """Height and width of the front-camera frame."""
    width_mult: float = 1.0
    """MobileNet width multiplier alpha: every layer has `max(8, round(alpha * c))` channels."""
    channels: tuple[int, int, int, int] = (16, 32, 64, 128)
    """Channels of the stem (stride 2) and of the stride-2, -4 and -8 stages at alpha = 1."""
    blocks: tuple[int, int, int] = (2, 2, 2)
    """Depthwise-separable blocks in the stride-2, -4 and -8 stages (the first of the stride-4
    and -8 stages downsamples)."""
    anchor_sizes: tuple[tuple[float, float], ...] = ((3.0, 5.0), (7.0, 11.0), (15.0, 24.0))
    """Two square default-box sides (px) per feature map (stride 2, 4, 8); one flag of six
    values on the command line."""
    aspect_ratios: tuple[float, ...] = (2.0, 0.5)
    """Extra width/height ratios, added to the first size of every feature map."""
    variances: tuple[float, float] = (0.1, 0.2)
    """SSD's encoding variances of the centre and the size offsets."""
    background_prior: float = 0.99
    """Initial background probability of every default box (the class bias init), so the
    first steps are not spent unlearning a uniform softmax over ~5000 mostly-empty boxes."""

    def __post_init__(self) -> None:
        if self.image_size % 8:
            raise ValueError(f"image_size must be a multiple of 8, got {self.image_size}")
        if len(self.anchor_sizes) != len(FEATURE_STRIDES):
            raise ValueError(f"anchor_sizes needs {len(FEATURE_STRIDES)} tuples (one per map)")
        if self.width_mult <= 0:
            raise ValueError(f"width_mult must be > 0, got {self.width_mult}")


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """SSD's matching and loss, and the optimiser."""

    iou_threshold: float = 0.5
    """A default box with IoU >= this with an object is matched to it."""
    neg_pos_ratio: float = 3.0
    """Hard negative mining: negatives kept per positive."""
    min_negatives: int = 8
    """Negatives kept in a frame without any object."""
    loc_weight: float = 1.0
    """alpha of SSD's loss: weight of the localisation term."""
    learning_rate: float = 1e-3
    """Adam step size (the peak of the schedule)."""
    decay_steps: int = 0
    """Cosine decay of the step size to 1% over this many steps after a 2% warm-up; 0 keeps it
    constant (the CLI sets it to --steps)."""
    grad_clip: float = 10.0
    """Gradients are clipped to this global norm."""
    weight_decay: float = 0.0
    """Decoupled weight decay (AdamW) when > 0."""


@dataclasses.dataclass(frozen=True)
class InferenceConfig:
    """Decoding and NMS of the raw predictions: how a saved detector is run."""

    score_threshold: float = 0.5
    """A class counts as found when its best box scores at least this."""
    nms_iou: float = 0.45
    """Greedy NMS drops boxes overlapping a better one of the same class by more than this."""
    nms_top_k: int = 32
    """Boxes per class entering NMS (the best-scoring ones)."""
    max_detections: int = 4
    """Boxes per class kept after NMS."""


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The simulated frames and their labels."""

    min_pixels: int = 2
    """An object with fewer visible pixels is not labelled (valid = 0)."""
    joint_noise: tuple[float, ...] = (1.2, 0.7, 0.9, 1.2, 1.2, 3.1416)
    """Half-widths (rad) of the uniform joint noise around `home_qpos` in generated frames."""
    target_margin: float = 0.05
    """Balls are sampled in the env's target box grown by this (m) on every side."""
    near_head_fraction: float = 0.25
    """Fraction of frames whose ball is placed within `near_head_radius` of the tip instead, so
    the data holds the close and occluded views a reaching policy produces."""
    near_head_radius: float = 0.06
    """Radius (m) of the ball offsets around the tip in those frames."""
    colour_jitter: float = 0.08
    """Relative uniform jitter of every geom colour and of the light (0 renders the nominal
    scene)."""

    def __post_init__(self) -> None:
        if len(self.joint_noise) != len(ARM_JOINTS):
            raise ValueError(f"joint_noise needs {len(ARM_JOINTS)} values")


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """Everything a detector run is built from: model, fit, inference and data settings."""

    model: ModelConfig = ModelConfig()
    fit: FitConfig = FitConfig()
    inference: InferenceConfig = InferenceConfig()
    data: DataConfig = DataConfig()
