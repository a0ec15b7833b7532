"""Flax Linen building blocks for Soft Actor-Critic (Haarnoja et al. 2018, the paper's agent).

An `MLP`; a tanh-squashed Gaussian `Actor` that returns `(mean, log_std)` of the pre-tanh
Gaussian; twin critics as one `nn.vmap`-ed `DoubleCritic` (params with a leading axis of
`num_qs`, output `(num_qs, B)`); and pure functions for reparameterised sampling of the squashed
Gaussian with the tanh change-of-variables correction of the log-probability (SAC paper, App. C).

Encoders are pluggable: `Actor` and `DoubleCritic` take an `encoder` module that maps the
observation dict to a feature vector `(B, F)` and is stored under the params key `"encoder"`
(so a pipeline can copy the critic's encoder into the actor, DrQ/CURL style). The state pipeline's
encoder is `ConcatEncoder`, identity on the named keys concatenated; the pixel pipelines' is
`PixelStateEncoder`: a `ConvEncoder` of both cameras stacked by channel (uint8 in, scaled to
[0, 1] inside), with the joint angles concatenated after it. This file imports nothing else of
the project.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

STATE_KEYS = ("joints", "tip", "target")
"""Observation keys the state pipeline feeds to the agent: joint angles (6), the tip's xyz (3) and
the ball's xyz (3), the paper's "ball's and agent's coordinates"."""


def default_init(scale: float = 2.0) -> nn.initializers.Initializer:
    """Truncated normal with variance `scale / fan_in` (He at 2, for ReLU layers).

    Orthogonal init (jaxrl) is the other common choice; its QR decompositions make the jitted
    SAC `init` compile slower (docs/PERFORMANCE.md, "Network initialisers").
    """
    return nn.initializers.variance_scaling(scale, "fan_in", "truncated_normal")


def flatten_obs(
    obs: Mapping[str, jax.Array], keys: Sequence[str], batch_ndim: int = 1
) -> jax.Array:
    """Concatenate `obs[k]` for `k` in `keys` along the last axis, each flattened past the batch.

    Args:
        obs: dict of arrays sharing a leading batch shape of `batch_ndim` axes; leaves may have
            any trailing shape. Integer leaves are cast to float32 (no rescaling).
        keys: which entries, in this order.
        batch_ndim: number of leading batch axes.

    Returns:
        `(*batch, F)` float32 features.
    """
    if not keys:
        raise ValueError("flatten_obs needs at least one key")
    parts = []
    for k in keys:
        x = jnp.asarray(obs[k], jnp.float32)
        parts.append(jnp.reshape(x, x.shape[:batch_ndim] + (-1,)))
    return jnp.concatenate(parts, axis=-1)


def flatten_state_obs(obs: Mapping[str, jax.Array]) -> jax.Array:
    """The state pipeline's input: `joints` (B, 6), `tip` (B, 3) and `target` (B, 3) -> (B, 12)."""
    return flatten_obs(obs, STATE_KEYS)


class ConcatEncoder(nn.Module):
    """Parameter-free encoder: the named observation entries concatenated (`flatten_obs`)."""

    keys: Sequence[str] = STATE_KEYS

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        return flatten_obs(obs, tuple(self.keys))


class MLP(nn.Module):
    """Dense layers with an activation between them (and after the last if `activate_final`)."""

    hidden_sizes: Sequence[int]
    activation: Callable[[jax.Array], jax.Array] = nn.relu
    activate_final: bool = False
    use_layer_norm: bool = False
    """LayerNorm before each activation (RLPD: keeps critics stable at high update ratios)."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, size in enumerate(self.hidden_sizes):
            x = nn.Dense(size, kernel_init=default_init())(x)
            if i + 1 < len(self.hidden_sizes) or self.activate_final:
                if self.use_layer_norm:
                    x = nn.LayerNorm()(x)
                x = self.activation(x)
        return x


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy head: obs -> (mean, log_std) of the pre-tanh Gaussian.

    `log_std` is squashed smoothly into `[log_std_min, log_std_max]` with a rescaled tanh, so it
    never leaves the range and its gradient never vanishes abruptly (CleanRL's choice).
    """

    action_size: int
    hidden_sizes: Sequence[int] = (256, 256)
    encoder: nn.Module | None = None
    """obs dict -> (B, F); None: `ConcatEncoder(STATE_KEYS)`."""
    detach_encoder: bool = False
    """Stop the actor's gradient at the encoder output (when the critic owns the encoder)."""
    use_layer_norm: bool = False
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(
        self, obs: Mapping[str, jax.Array], features: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """`features`: the encoder's output for `obs`, computed by the caller (the encoder is
        then skipped: `sac.encode_once_step` encodes each batch once for actor and critic)."""
        if features is None:
            encoder = self.encoder if self.encoder is not None else ConcatEncoder(name="encoder")
            features = encoder(obs)
        if self.detach_encoder:
            features = jax.lax.stop_gradient(features)
        x = MLP(self.hidden_sizes, activate_final=True, use_layer_norm=self.use_layer_norm)(
            features
        )
        mean = nn.Dense(self.action_size, kernel_init=default_init(1e-4), name="mean")(x)
        raw = nn.Dense(self.action_size, kernel_init=default_init(1e-4), name="log_std")(x)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (
            jnp.tanh(raw) + 1.0
        )
        return mean, log_std


class QHead(nn.Module):
    """One Q function on precomputed features: concat(features, action) -> MLP -> (B,)."""

    hidden_sizes: Sequence[int] = (256, 256)
    use_layer_norm: bool = False

    @nn.compact
    def __call__(self, features: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([features, action], axis=-1)
        x = MLP(self.hidden_sizes, activate_final=True, use_layer_norm=self.use_layer_norm)(x)
        return nn.Dense(1, kernel_init=default_init(1.0))(x)[..., 0]


class DoubleCritic(nn.Module):
    """`num_qs` Q functions as one vmapped module over a leading params axis; -> (num_qs, B).

    The encoder runs once and is shared by all heads (params `"encoder"`); the heads' params sit
    under `"qs"` with a leading axis of size `num_qs`.
    """

    hidden_sizes: Sequence[int] = (256, 256)
    num_qs: int = 2
    encoder: nn.Module | None = None
    """obs dict -> (B, F); None: `ConcatEncoder(STATE_KEYS)`."""
    use_layer_norm: bool = False

    @nn.compact
    def __call__(
        self, obs: Mapping[str, jax.Array], action: jax.Array, features: jax.Array | None = None
    ) -> jax.Array:
        """`features`: the encoder's output for `obs`, made by the caller (skips the encoder)."""
        if features is None:
            encoder = self.encoder if self.encoder is not None else ConcatEncoder(name="encoder")
            features = encoder(obs)
        heads = nn.vmap(
            QHead,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_qs,
        )
        return heads(self.hidden_sizes, self.use_layer_norm, name="qs")(features, action)


# ---- the squashed Gaussian as pure functions -----------------------------------------------------

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def gaussian_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log-density of a diagonal Gaussian at `u`, summed over the last (action) axis."""
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - _HALF_LOG_2PI, axis=-1)


def tanh_log_det_jacobian(u: jax.Array) -> jax.Array:
    """sum_i log(1 - tanh(u_i)^2), written as 2 (log 2 - u - softplus(-2u)) to stay finite."""
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def sample_tanh_gaussian(
    key: jax.Array, mean: jax.Array, log_std: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample of a = tanh(mean + std * eps) and its log-probability.

    Args:
        key: PRNG key.
        mean, log_std: `(B, A)` from `Actor`.

    Returns:
        action `(B, A)` in (-1, 1); log_prob `(B,)` = log N(u) - sum log(1 - tanh(u)^2).
    """
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    log_prob = gaussian_log_prob(u, mean, log_std) - tanh_log_det_jacobian(u)
    return jnp.tanh(u), log_prob


def deterministic_action(mean: jax.Array) -> jax.Array:
    """The squashed mode used for evaluation: tanh(mean)."""
    return jnp.tanh(mean)


# ---- pixel encoders (the paper's third and fourth pipelines) ------------------------------------

PIXEL_ENCODER = "pixel_encoder"
"""Params key of the convolutional part inside `PixelStateEncoder` (what CURL trains and copies)."""


def stack_cameras(pixels: jax.Array) -> jax.Array:
    """Camera frames stacked by channel: `(..., N, H, W, 3)` -> `(..., H, W, 3N)`.

    The env's `pixels` (front, wrist) become the paper's single (64, 64, 6) image: channels 0-2
    are the front camera's RGB, 3-5 the wrist camera's. Any dtype (uint8 stays uint8).
    """
    x = jnp.moveaxis(pixels, -4, -2)  # (..., H, W, N, 3)
    return jnp.reshape(x, x.shape[:-2] + (-1,))


def center_crop(images: jax.Array, size: int) -> jax.Array:
    """The central `size` x `size` window of `(..., H, W, C)` images (top-left rounding down)."""
    height, width = images.shape[-3], images.shape[-2]
    if size > min(height, width):
        raise ValueError(f"crop {size} is larger than the {height}x{width} frames")
    top, left = (height - size) // 2, (width - size) // 2
    return images[..., top : top + size, left : left + size, :]


class ConvEncoder(nn.Module):
    """Camera frames -> features: 3x3 VALID convs with ReLU, flatten, dense layers, dense out.

    Input is the env's layout `(..., N_cam, H, W, 3)` uint8; the cameras are stacked by channel
    (`stack_cameras`) and scaled to [0, 1] here, so frames stay uint8 in the replay buffer.
    Frames larger than `crop_size` are centre-cropped first: training feeds random crops of
    exactly `crop_size`, acting feeds whole frames, and both then see the same window on average.

    With `strides=(2, 1)` and no hidden layers this is CURL's pixel encoder (Laskin et al. 2020,
    after SAC-AE): conv stride 2, then stride 1, dense to `features`, LayerNorm, tanh; two convs
    are the paper's CURL encoder, four CURL's own.
    """

    filters: Sequence[int] = (32, 32)
    """Output channels of each conv layer."""
    strides: Sequence[int] = (2, 1)
    """Stride of each conv layer (same length as `filters`)."""
    kernel_size: int = 3
    hidden_sizes: Sequence[int] = ()
    """ReLU dense layers between the flattened convs and the output layer."""
    features: int = 50
    """Output width."""
    layer_norm_tanh: bool = True
    """LayerNorm then tanh on the output (SAC-AE/CURL): bounded features, a steady critic input
    and bilinear logits that stay in range."""
    crop_size: int | None = None
    """Centre-crop larger frames to this side first; None: use frames as they come."""
    compute_dtype: str = "float32"
    """Dtype the convs and dense layers compute in (`bfloat16`: half the memory traffic, and the
    GPU's bf16 tensor cores); the params stay float32 (cast per use), the LayerNorm and the
    output are float32, so the losses downstream are too."""

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        if len(self.filters) != len(self.strides):
            raise ValueError(f"filters {self.filters} and strides {self.strides} differ in length")
        dtype = jnp.dtype(self.compute_dtype)
        x = stack_cameras(pixels)  # (..., H, W, 6)
        if self.crop_size is not None and x.shape[-2] > self.crop_size:
            x = center_crop(x, self.crop_size)
        x = (x.astype(jnp.float32) / 255.0).astype(dtype)
        for width, stride in zip(self.filters, self.strides, strict=True):
            x = nn.Conv(
                width,
                (self.kernel_size, self.kernel_size),
                strides=stride,
                padding="VALID",
                kernel_init=default_init(),
                dtype=dtype,
            )(x)
            x = nn.relu(x)
        x = jnp.reshape(x, x.shape[:-3] + (-1,))
        for size in self.hidden_sizes:
            x = nn.relu(nn.Dense(size, kernel_init=default_init(), dtype=dtype)(x))
        x = nn.Dense(self.features, kernel_init=default_init(1.0), dtype=dtype)(x)
        x = x.astype(jnp.float32)
        if self.layer_norm_tanh:
            x = jnp.tanh(nn.LayerNorm()(x))
        return x


def in_float32(module: nn.Module) -> nn.Module:
    """`module` with every `compute_dtype` in it (its own and its submodules') set to float32:
    the same params, the same maths, without bf16's rounding. The policy acts with it
    (`sac.select_action`), so collecting, evaluating and the NumPy export (`mjx_reach.policy`)
    compute one function of the weights, whatever dtype the learner's updates use."""
    updates: dict[str, object] = {}
    for field in dataclasses.fields(module):
        value = getattr(module, field.name)
        if field.name in ("parent", "name"):
            continue
        if isinstance(value, nn.Module):
            cast = in_float32(value)
            if cast is not value:
                updates[field.name] = cast
        elif field.name == "compute_dtype" and value != "float32":
            updates[field.name] = "float32"
    return module.clone(**updates) if updates else module


class PixelStateEncoder(nn.Module):
    """obs dict -> concat(pixel features, flat proprioception): the pixel pipelines' encoder.

    The conv part sits under the params key `PIXEL_ENCODER`, so CURL can read and train it alone;
    the proprioceptive entries (joint angles) join after it, untouched.
    """

    pixel_encoder: nn.Module
    """`(..., N_cam, H, W, 3)` uint8 -> `(..., F)`, e.g. `ConvEncoder`."""
    keys: Sequence[str] = ("joints",)
    """Flat observation entries concatenated after the pixel features."""
    pixel_key: str = "pixels"

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        features = self.pixel_encoder(obs[self.pixel_key])
        if not self.keys:
            return features
        state = flatten_obs(obs, tuple(self.keys), batch_ndim=features.ndim - 1)
        return jnp.concatenate([features, state], axis=-1)
