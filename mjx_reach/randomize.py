"""Domain randomisation of the rendered scene: per-env, per-episode draws, as pure functions.

A policy trained on one clean simulated scene meets another camera, another room and another
robot finish on the real UR3. Each way the frames may differ is a range in `RandomizeConfig`
(0: off, the default), drawn for every env at every reset from its reset key
(`Randomizer.draw`) and kept in `State.info["randomize"]` (`Draws`, MuJoCo Playground's place
for per-episode randomisation), so an episode keeps one look and the next one gets another;
the same key gives the same draws. Each part draws from its own `fold_in` of a stream of the
reset key apart from the physics', so the envs' poses and balls are those of the clean env with
the same key, and a part's draws do not depend on which other parts are on.

- colours: the ball's, every robot geom's (pedestal, links, joints, head) and the floor's rgb;
- light: the direction towards the light and the diffuse and ambient intensities;
- camera: each camera's position and orientation (in its own frame) and field of view;
- image: brightness, contrast and Gaussian noise on the frames (a fresh noise pattern each step);
- distractor: a second ball, of another colour, placed in the target box.

Only the frames change: the physics, the observed joint angles and tip and ball positions, the
reward and success are those of the clean env. The distractor is a mocap body with a sphere
that collides with nothing, added to the model only when it is on (`add_distractor`), so the
clean model is the file's.

Backends (`check_backend`): the JAX and Pallas casters take every part (the colours, light and
fields of view as a per-env `render.Look`); MJX's Warp renderer bakes the model's colours,
lights and fields of view into its context, so it takes the camera pose, the image
post-process and the distractor (in its model colour) only.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections.abc import Iterable
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jax.scipy.spatial.transform import Rotation
from mujoco import mjx

from mjx_reach import render

INFO_KEY = "randomize"
"""Where a randomised env keeps its episode's `Draws`: `State.info[INFO_KEY]`."""
STREAM = 0x5EED
"""`fold_in` of the reset key that the draws come from (the physics uses its split)."""
DISTRACTOR = "distractor"
"""Name of the distractor's mocap body and geom."""
DISTRACTOR_RGB = (0.1, 0.6, 0.15)
"""The distractor's model colour (green), the centre of its colour range."""
DISTRACTOR_TRIES = 8
"""The distractor is the farthest from the ball of this many uniform draws in the target box."""

# The standard normal's quantiles at the midpoints of 256 equal-probability bins, scaled to unit
# variance: a random byte indexes a Gaussian draw, 4 per 32 random bits and no erfinv (the
# noise's cost is its random bits: a normal draw takes 32 of them; the frames are uint8 anyway).
_NORMAL_BYTES = np.asarray(
    [statistics.NormalDist().inv_cdf((i + 0.5) / 256) for i in range(256)], np.float64
)
_NORMAL_BYTES = (_NORMAL_BYTES / _NORMAL_BYTES.std()).astype(np.float32)
# Each draw's `fold_in` index is its place here, fixed, so no draw depends on which others run.
_DRAWS = (
    "ball", "robot", "floor", "distractor", "light_dir", "diffuse", "ambient", "camera_pos",
    "camera_turn", "fovy", "noise_std", "brightness", "contrast", "noise", "place",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class RandomizeConfig:
    """Ranges of the per-episode randomisation of the frames; every one 0 (off) by default.
    Frozen and JSON-able (`EnvConfig.randomize`, saved with every run)."""

    ball_colour: float = 0.0
    """Half-width of a uniform offset added to each rgb channel of the ball (colours in [0, 1],
    clipped)."""
    robot_colour: float = 0.0
    """The same for each robot geom, one draw per geom (pedestal, links, joints, head)."""
    floor_colour: float = 0.0
    """The same for the floor."""
    light_angle: float = 0.0
    """Degrees: the light comes from a direction uniform in the cone of this half-angle about
    the model's."""
    light_diffuse: float = 0.0
    """Relative half-width: the light's diffuse intensity times U(1 - a, 1 + a)."""
    light_ambient: float = 0.0
    """Relative half-width: the ambient term times U(1 - a, 1 + a)."""
    camera_pos: float = 0.0
    """Metres: each camera moved by U(-a, a) along each of its own axes."""
    camera_angle: float = 0.0
    """Degrees: each camera turned by a rotation vector of components U(-a, a) in its frame."""
    camera_fovy: float = 0.0
    """Degrees: each camera's vertical field of view plus U(-a, a)."""
    noise: float = 0.0
    """Gaussian pixel noise of standard deviation U(0, a) per episode (in units of the full
    intensity range; drawn at 256 equal-probability levels), a fresh pattern every step."""
    brightness: float = 0.0
    """Half-width of an offset added to every pixel (in units of the full intensity range)."""
    contrast: float = 0.0
    """Relative half-width: every pixel scaled about mid-grey by U(1 - a, 1 + a)."""
    distractor: bool = False
    """A second ball, green (`DISTRACTOR_RGB`), in the target box in every episode, the
    farthest of `DISTRACTOR_TRIES` draws from the ball; it touches nothing."""
    distractor_colour: float = 0.0
    """Half-width of a uniform offset added to each rgb channel of the distractor."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name != "distractor" and not value >= 0:
                raise ValueError(f"randomize.{f.name} must be >= 0, got {value}")
        for name in ("light_diffuse", "light_ambient", "contrast"):
            if getattr(self, name) >= 1:  # the factor U(1 - a, 1 + a) must stay positive
                raise ValueError(f"randomize.{name} must be < 1, got {getattr(self, name)}")
        if self.light_angle > 90:
            raise ValueError(f"randomize.light_angle must be <= 90, got {self.light_angle}")
        if self.distractor_colour > 0 and not self.distractor:
            raise ValueError("randomize.distractor_colour needs randomize.distractor")

    @property
    def enabled(self) -> bool:
        return self != RandomizeConfig()

    @property
    def colours(self) -> bool:
        return any(getattr(self, n) > 0 for n in GROUPS["ball"] + GROUPS["robot"] + GROUPS["floor"])

    def scaled(self, factor: float) -> RandomizeConfig:
        """Every range times `factor` (the distractor stays as it is)."""
        if not factor >= 0:
            raise ValueError(f"the randomisation scale must be >= 0, got {factor}")
        return dataclasses.replace(
            self,
            **{
                f.name: getattr(self, f.name) * factor
                for f in dataclasses.fields(self)
                if f.name != "distractor"
            },
        )

    def only(self, groups: Iterable[str]) -> RandomizeConfig:
        """These `GROUPS` of ranges as they are, every other part off."""
        groups = tuple(groups)
        unknown = sorted(set(groups) - set(GROUPS))
        if unknown:
            raise ValueError(f"unknown randomisation parts {unknown}; the parts: {list(GROUPS)}")
        kept = {name for g in groups for name in GROUPS[g]}
        return RandomizeConfig(**{n: getattr(self, n) for n in kept})


Part = Literal["ball", "robot", "floor", "light", "camera", "image", "distractor"]
"""A name of `GROUPS` (the CLI's --randomize-only)."""
GROUPS: dict[str, tuple[str, ...]] = {
    "ball": ("ball_colour",),
    "robot": ("robot_colour",),
    "floor": ("floor_colour",),
    "light": ("light_angle", "light_diffuse", "light_ambient"),
    "camera": ("camera_pos", "camera_angle", "camera_fovy"),
    "image": ("noise", "brightness", "contrast"),
    "distractor": ("distractor", "distractor_colour"),
}
"""The parts one can evaluate alone (`RandomizeConfig.only`), by the fields they hold."""

_DEFAULT = RandomizeConfig(
    ball_colour=0.1,
    robot_colour=0.15,
    floor_colour=0.2,
    light_angle=25.0,
    light_diffuse=0.3,
    light_ambient=0.3,
    camera_pos=0.02,
    camera_angle=2.0,
    camera_fovy=2.0,
    noise=0.03,
    brightness=0.08,
    contrast=0.2,
)
Preset = Literal["off", "default", "distractor"]
"""A name of `PRESETS` (the CLI's --randomize)."""
PRESETS: dict[str, RandomizeConfig] = {
    "off": RandomizeConfig(),
    "default": _DEFAULT,
    "distractor": dataclasses.replace(_DEFAULT, distractor=True, distractor_colour=0.2),
}
"""Named ranges: `default` varies everything but adds no distractor; `distractor` adds it."""


def resolve(
    preset: str,
    scale: float = 1.0,
    only: Iterable[str] = (),
    trained: RandomizeConfig | None = None,
) -> RandomizeConfig:
    """The ranges a command asks for: `preset` (a `PRESETS` name, or `train` for `trained`,
    the run's own), times `scale`, restricted to the parts `only` names (all if empty)."""
    if preset == "train":
        if trained is None:
            raise ValueError("the 'train' randomisation needs the run's own ranges")
        config = trained
    elif preset in PRESETS:
        config = PRESETS[preset]
    else:
        raise ValueError(f"unknown randomisation preset {preset!r}; presets: {list(PRESETS)}")
    only = tuple(only)
    if only:
        if not config.enabled:
            raise ValueError(
                f"randomising only {', '.join(only)} needs ranges: name a --randomize preset other "
                "than off (or a run trained with randomisation)"
            )
        config = config.only(only)
    return config.scaled(scale) if scale != 1.0 else config


def check_backend(config: RandomizeConfig, backend: str) -> None:
    """ValueError naming the parts `backend` cannot render (Warp: colours, light, field of view)."""
    if backend != "warp":
        return
    baked = ("ball_colour", "robot_colour", "floor_colour", "distractor_colour", *GROUPS["light"])
    bad = [n for n in (*baked, "camera_fovy") if getattr(config, n) > 0]
    if bad:
        raise ValueError(
            f"render_backend 'warp' bakes the model's colours, light and fields of view into its "
            f"context, so it cannot randomise {', '.join(bad)}: use render_backend 'jax' or "
            "'pallas', or only the camera pose, image and distractor parts"
        )


def add_distractor(spec: mujoco.MjSpec) -> None:
    """Add the distractor to a model spec: a mocap body with a sphere the ball's size, that
    collides with nothing and weighs nothing (the physics is unchanged), green."""
    ball = spec.geom("ball")
    body = spec.worldbody.add_body(name=DISTRACTOR, mocap=True, pos=[0.3, -0.1, 0.2])
    body.add_geom(
        name=DISTRACTOR,
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[float(ball.size[0]), 0.0, 0.0],
        rgba=[*DISTRACTOR_RGB, 1.0],
        contype=0,
        conaffinity=0,
        density=0.0,
    )


@struct.dataclass
class Draws:
    """One env's randomisation for its episode (a leading axis B when batched); a field is None
    where its part is off."""

    look: render.Look | None
    """Colours, light and fields of view for the JAX and Pallas casters."""
    camera_offset: jax.Array | None
    """(C, 3) m: each camera's move, in its own frame."""
    camera_turn: jax.Array | None
    """(C, 3, 3): each camera's turn, in its own frame (its world orientation times it)."""
    image: jax.Array | None
    """(3,): noise standard deviation, brightness offset, contrast factor."""
    noise_key: jax.Array | None
    """Key of the image noise; `fold_in` of the episode's step gives each frame's."""


class Randomizer:
    """The draws and their use for one env, with the model's indices baked in (static).

    Args:
      config: the ranges.
      mj_model: the env's model (with the distractor when `config.distractor`).
      scene: the env's `render.make_scene` of it (the colour table rows and cameras).
      target_box: (low, high) corners of the box the ball, and so the distractor, is drawn in.
    """

    def __init__(
        self,
        config: RandomizeConfig,
        mj_model: mujoco.MjModel,
        scene: render.Scene,
        target_box: tuple[tuple[float, ...], tuple[float, ...]],
    ):
        self.config = config
        self.scene = scene
        m = mj_model
        row = {g: j for j, g in enumerate(scene.geom_ids)}  # geom id -> colour table row
        self._ball_row = row[m.geom("ball").id]
        self._floor_row = row[m.geom("floor").id]
        # The distractor is no robot geom, even where the config leaves it out of the draws.
        self._distractor_row = row.get(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, DISTRACTOR))
        self.distractor_mocap = (
            int(m.body_mocapid[m.body(DISTRACTOR).id]) if config.distractor else None
        )
        others = {self._ball_row, self._floor_row, self._distractor_row}
        self._robot_rows = np.asarray([j for j in range(len(scene.geom_ids)) if j not in others])
        self._box = tuple(np.asarray(c, np.float32) for c in target_box)
        self._fovy = np.asarray([m.cam_fovy[c] for c in scene.cam_ids], np.float64)
        if np.any(self._fovy - config.camera_fovy <= 0) or np.any(
            self._fovy + config.camera_fovy >= 180
        ):
            raise ValueError(
                f"randomize.camera_fovy {config.camera_fovy} takes a camera's field of view "
                f"({self._fovy.tolist()} degrees) out of (0, 180)"
            )
        # An orthonormal frame around the model's light direction, for its cone.
        to_light = np.asarray(scene.light_dir, np.float64)
        side = np.cross(to_light, [1.0, 0.0, 0.0] if abs(to_light[0]) < 0.9 else [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        self._light_frame = np.stack([to_light, side, np.cross(to_light, side)]).astype(np.float32)

    def draw(self, key: jax.Array) -> Draws:
        """One episode's draws from the env's reset `key` (its own stream of it)."""
        cfg, sc = self.config, self.scene
        key = jax.random.fold_in(key, STREAM)

        def uniform(name, shape, half_width, centre=0.0):
            sub = jax.random.fold_in(key, _DRAWS.index(name))
            return centre + jax.random.uniform(sub, shape, minval=-half_width, maxval=half_width)

        look = {}
        if cfg.colours or cfg.distractor_colour > 0:
            colour = sc.colour
            changes = [
                ("ball", [self._ball_row], cfg.ball_colour),
                ("robot", self._robot_rows, cfg.robot_colour),
                ("floor", [self._floor_row], cfg.floor_colour),
                ("distractor", [self._distractor_row], cfg.distractor_colour),
            ]
            for name, rows, half_width in changes:
                if half_width > 0:
                    rows = np.asarray(rows)
                    new = colour[rows] + uniform(name, (len(rows), 3), half_width)
                    colour = colour.at[rows].set(jnp.clip(new, 0.0, 1.0))
            look["colour"] = colour
        if cfg.light_angle > 0:  # uniform on the cap: cos of the angle uniform in [cos a, 1]
            u, phi = uniform("light_dir", (2,), 0.5, 0.5)
            cos = 1.0 - u * (1.0 - math.cos(math.radians(cfg.light_angle)))
            sin = jnp.sqrt(jnp.maximum(1.0 - cos * cos, 0.0))
            phi = 2.0 * math.pi * phi
            weights = jnp.stack([cos, sin * jnp.cos(phi), sin * jnp.sin(phi)])
            look["light_dir"] = jnp.matmul(weights, self._light_frame, precision=render.EXACT)
        for name, base in (("diffuse", sc.diffuse), ("ambient", sc.ambient)):
            half_width = getattr(cfg, f"light_{name}")
            if half_width > 0:
                look[name] = base * uniform(name, (), half_width, 1.0)
        if cfg.camera_fovy > 0:
            fovy = uniform("fovy", self._fovy.shape, cfg.camera_fovy, self._fovy)
            half = np.tan(np.radians(self._fovy) / 2)
            look["ray_scale"] = (jnp.tan(jnp.radians(fovy) / 2) / half).astype(jnp.float32)

        n_cam = len(sc.cam_ids)
        offset = turn = image = noise_key = None
        if cfg.camera_pos > 0 or cfg.camera_angle > 0:
            offset = uniform("camera_pos", (n_cam, 3), cfg.camera_pos)
            rotvec = uniform("camera_turn", (n_cam, 3), math.radians(cfg.camera_angle))
            turn = Rotation.from_rotvec(rotvec).as_matrix().astype(jnp.float32)
        if cfg.noise > 0 or cfg.brightness > 0 or cfg.contrast > 0:
            image = jnp.stack(
                [
                    uniform("noise_std", (), cfg.noise / 2, cfg.noise / 2),
                    uniform("brightness", (), cfg.brightness),
                    uniform("contrast", (), cfg.contrast, 1.0),
                ]
            )
            noise_key = jax.random.fold_in(key, _DRAWS.index("noise")) if cfg.noise > 0 else None
        return Draws(
            look=render.Look(**look) if look else None,
            camera_offset=offset,
            camera_turn=turn,
            image=image,
            noise_key=noise_key,
        )

    def distractor_position(self, key: jax.Array, ball: jax.Array) -> jax.Array:
        """(3,) world position of the distractor for the episode of reset `key` with the ball at
        `ball` (3,): the farthest from it of `DISTRACTOR_TRIES` uniform draws in the box."""
        key = jax.random.fold_in(jax.random.fold_in(key, STREAM), _DRAWS.index("place"))
        low, high = self._box
        tries = jax.random.uniform(key, (DISTRACTOR_TRIES, 3), minval=low, maxval=high)
        return tries[jnp.argmax(jnp.sum((tries - ball) ** 2, axis=1))]

    def view(self, data: mjx.Data, draws: Draws) -> mjx.Data:
        """One env's `data` with its cameras moved and turned by `draws` (for rendering only:
        the env keeps the unmoved `data`)."""
        if draws.camera_offset is None:
            return data
        cids = np.asarray(self.scene.cam_ids)
        xmat, xpos = data.cam_xmat[cids], data.cam_xpos[cids]  # (C, 3, 3), (C, 3)
        return data.replace(
            cam_xpos=data.cam_xpos.at[cids].set(
                xpos + jnp.einsum("cij,cj->ci", xmat, draws.camera_offset, precision=render.EXACT)
            ),
            cam_xmat=data.cam_xmat.at[cids].set(
                jnp.matmul(xmat, draws.camera_turn, precision=render.EXACT)
            ),
        )

    def develop(self, rgb: jax.Array, draws: Draws, step: jax.Array) -> jax.Array:
        """One env's frames `rgb` (C, H, W, 3) uint8 with its brightness, contrast and noise
        (the noise of episode step `step`)."""
        if draws.image is None:
            return rgb
        std, brightness, contrast = draws.image[0], draws.image[1], draws.image[2]
        x = (rgb.astype(jnp.float32) / 255.0 - 0.5) * contrast + (0.5 + brightness)
        if draws.noise_key is not None:
            x = x + std * _normal_bytes(jax.random.fold_in(draws.noise_key, step), x.shape)
        return (jnp.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(jnp.uint8)


def _normal_bytes(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Standard normal noise of `shape`, float32, at one random byte per value (`_NORMAL_BYTES`)."""
    n = math.prod(shape)
    words = jax.random.bits(key, (-(-n // 4),), jnp.uint32)
    index = jax.lax.bitcast_convert_type(words, jnp.uint8).reshape(-1)[:n]
    return jnp.asarray(_NORMAL_BYTES)[index].reshape(shape)
