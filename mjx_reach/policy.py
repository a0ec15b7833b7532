"""Run an exported policy (`python train.py export`) with NumPy alone: no JAX, Flax or MuJoCo.

    from mjx_reach import policy
    pi = policy.load("policy.npz")
    pi.reset()                                   # at the start of every episode
    velocity = pi.act(frames, joints)            # (6,) rad/s, every 0.05 s

`frames` are the two cameras' RGB images, uint8 `(2, H, W, 3)`, front then wrist (row 0 at the
top), `joints` the six joint angles (rad). The `state` pipeline reads the privileged tip and ball
positions instead of frames (`act(None, joints, tip=..., target=...)`).

The forward pass is the JAX one, written in NumPy (float32): the encoder (`networks.ConcatEncoder`,
or `networks.ConvEncoder` on both cameras stacked by channel with the joints after it), the actor
MLP, tanh of the mean (the greedy action of `sac.select_action(..., deterministic=True)`), and the
env's action scaling (`env.ReachEnv.advance`): times the velocity limits, then limited so no joint
leaves its range within one control period. The detector pipelines run the SSD-lite of
`detector.SSDLite` on the front frame and keep the memory of `detector_obs.DetectorObsEnv`:
`boxes` measures the head-ball box distance on steps 0, 5, 10, ... of the episode into a 5-deep
FIFO (filled with the first reading, zeros if that first detection misses, nothing pushed on a
miss); `boxes-offset` keeps the same FIFO of the signed head-to-ball offset (dx, dy); `pixel`
holds the ball's box centre found on the episode's first frame. Only the best box
of each class is needed: greedy NMS never drops the best-scoring box, so it is the argmax of the
class probability.

This file imports nothing but NumPy and the standard library: it runs on a robot's computer
from a copy of itself.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

FORMAT = "mjx_reach.policy"
VERSION = 1
"""Version of the file layout (`mjx_reach.export`); `load` refuses any other."""


def load(path: str | Path) -> Policy:
    """The policy exported to `path` (ValueError if it is not one of this format's version)."""
    with np.load(Path(path), allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays.pop("meta")))
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(
            f"{path} is not a {FORMAT} file of version {VERSION} (format {meta.get('format')!r}, "
            f"version {meta.get('version')!r}): export it again with this version"
        )
    return Policy(meta, arrays)


class Policy:
    """An exported greedy policy and the episode memory its pipeline needs.

    Attributes:
        meta: the file's description (pipeline, observation layout, action scaling, cameras).
        pipeline: `state`, `image`, `image-aug`, `curl`, `boxes`, `boxes-offset` or `pixel`.
        step: control steps taken in this episode (the detector pipelines' clock).
        memory: the detector pipelines' observation entry (`boxes` (5,), `offsets` (10,) or
            `ball_px` (2,)).
    """

    def __init__(self, meta: dict[str, Any], arrays: dict[str, np.ndarray]):
        self.meta = meta
        self.pipeline: str = meta["pipeline"]
        self._w = arrays
        action = meta["action"]
        self._limits = np.asarray(action["velocity_limits"], np.float32)
        self._low = np.asarray(action["joint_low"], np.float32)
        self._high = np.asarray(action["joint_high"], np.float32)
        self._dt = np.float32(action["control_dt"])
        self._detector = meta.get("detector")
        if self._detector is not None:
            self._camera = meta["observation"]["pixels"]["cameras"].index(self._detector["camera"])
        self.step = 0
        self.memory: np.ndarray | None = None
        self.reset()

    def reset(self) -> None:
        """Start a new episode: the detector pipelines forget their readings."""
        self.step = 0
        if self._detector is not None:
            mode, history = self._detector["mode"], self._detector["history"]
            size = {"boxes": history, "offset": 2 * history, "pixel": 2}[mode]
            self.memory = np.zeros(size, np.float32)

    def act(
        self,
        frames: np.ndarray | None,
        joints: np.ndarray,
        *,
        tip: np.ndarray | None = None,
        target: np.ndarray | None = None,
    ) -> np.ndarray:
        """Joint velocities (6,) float32 in rad/s for this control step; advances the episode.

        Args:
            frames: (2, H, W, 3) uint8, front then wrist camera (None for the state pipeline).
            joints: (6,) joint angles in rad.
            tip, target: (3,) the tip and ball positions (m, sim world frame): the state
                pipeline only.
        """
        return self.action(self.observe(frames, joints, tip=tip, target=target))

    def observe(
        self,
        frames: np.ndarray | None,
        joints: np.ndarray,
        *,
        tip: np.ndarray | None = None,
        target: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """The observation dict the actor reads at this step (running the detector if due), and
        one step further in the episode."""
        given = {"pixels": frames, "joints": joints, "tip": tip, "target": target}
        obs = {}
        for key, spec in self.meta["observation"].items():
            value = given[key]
            if value is None:
                raise ValueError(f"the {self.pipeline} policy needs {key} {spec['shape']}")
            value = np.asarray(value)
            if list(value.shape) != spec["shape"]:
                raise ValueError(f"{key} must have shape {spec['shape']}, got {value.shape}")
            if spec["dtype"] == "uint8" and value.dtype != np.uint8:
                raise ValueError(f"{key} must be uint8, got {value.dtype}")
            if value.dtype != np.uint8 and not np.all(np.isfinite(value)):
                raise ValueError(f"{key} holds non-finite values: {value}")
            obs[key] = value if spec["dtype"] == "uint8" else value.astype(np.float32)
        if self._detector is not None:
            self._remember(obs.pop("pixels")[self._camera])
            obs[self._detector["obs_key"]] = self.memory.copy()
        self.step += 1
        return obs

    def action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Joint velocities (6,) float32 rad/s of one observation dict (no episode memory)."""
        x = self._features(obs)
        actor = self.meta["actor"]
        for i in range(actor["hidden"]):
            x = _dense(x, self._w, f"actor/hidden{i}")
            if actor["layer_norm"]:
                x = _layer_norm(x, self._w, f"actor/norm{i}", actor["layer_norm_epsilon"])
            x = np.maximum(x, 0.0)
        command = np.tanh(_dense(x, self._w, "actor/mean")) * self._limits
        # The env's rule: no joint passes its range within one control period.
        q = obs["joints"]
        low = np.minimum((self._low - q) / self._dt, 0.0)
        high = np.maximum((self._high - q) / self._dt, 0.0)
        return np.clip(command, low, high).astype(np.float32)

    # ---- encoder ------------------------------------------------------------------------------

    def _features(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        enc = self.meta["encoder"]
        flat = [np.reshape(obs[k], -1).astype(np.float32) for k in enc["keys"]]
        if enc["type"] == "concat":
            return np.concatenate(flat)
        pixels = obs[enc["pixel_key"]]  # (N, H, W, 3) -> (H, W, 3N), cameras stacked by channel
        x = np.moveaxis(pixels, 0, 2).reshape(pixels.shape[1], pixels.shape[2], -1)
        crop = enc["crop_size"]
        if crop is not None and x.shape[1] > crop:
            top, left = (x.shape[0] - crop) // 2, (x.shape[1] - crop) // 2
            x = x[top : top + crop, left : left + crop]
        x = x.astype(np.float32) / np.float32(255.0)
        for i, stride in enumerate(enc["strides"]):
            x = np.maximum(_conv(x, self._w, f"encoder/conv{i}", stride), 0.0)
        x = x.reshape(-1)
        for i in range(enc["hidden"]):
            x = np.maximum(_dense(x, self._w, f"encoder/dense{i}"), 0.0)
        x = _dense(x, self._w, "encoder/out")
        if enc["layer_norm_tanh"]:
            x = np.tanh(_layer_norm(x, self._w, "encoder/norm", enc["layer_norm_epsilon"]))
        return np.concatenate([x, *flat])

    # ---- detector pipelines -------------------------------------------------------------------

    def _remember(self, front: np.ndarray) -> None:
        """Update `memory` from the front frame (H, W, 3) as `DetectorObsEnv` does (a new
        episode's FIFO is already zeros: `reset`)."""
        det, first = self._detector, self.step == 0
        if det["mode"] == "pixel":
            if first:  # the episode's first frame decides, found or not
                self.memory = self.detect(front)[1][1].astype(np.float32)
            return
        if self.step % det["every"]:
            return
        found, centres = self.detect(front)
        if found.all():
            offset = (centres[1] - centres[0]).astype(np.float32)  # head to ball
            reading = offset if det["mode"] == "offset" else np.linalg.norm(offset, keepdims=True)
            if first:
                self.memory = np.tile(reading, det["history"]).astype(np.float32)
            else:
                self.memory = np.append(self.memory[reading.size :], reading).astype(np.float32)

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The detector on one frame (H, W, 3) uint8: found (2,) bool and the best box centres
        (2, 2) `(x, y)` / image size of the head and the ball."""
        det, w = self._detector, self._w
        x = image.astype(np.float32) / np.float32(255.0) - np.float32(0.5)
        x = _relu6(_conv(x, w, "detector/stem", det["stem_stride"], same=True))
        features = []
        for s, strides in enumerate(det["stage_strides"]):
            for b, stride in enumerate(strides):
                x = _separable(x, w, f"detector/stage{s}_block{b}", stride, activate=True)
            features.append(x)
        logits = [
            _separable(f, w, f"detector/cls{i}", 1).reshape(-1, 3) for i, f in enumerate(features)
        ]
        offsets = [
            _separable(f, w, f"detector/loc{i}", 1).reshape(-1, 4) for i, f in enumerate(features)
        ]
        logits, offsets = np.concatenate(logits), np.concatenate(offsets)
        probs = np.exp(logits - logits.max(axis=-1, keepdims=True))
        probs /= probs.sum(axis=-1, keepdims=True)
        best = np.argmax(probs[:, 1:], axis=0)  # (2,): head, ball
        scores = probs[best, [1, 2]]
        priors, (v_centre, v_size) = w["detector/priors"][best], det["variances"]
        centre = priors[:, :2] + offsets[best, :2] * np.float32(v_centre) * priors[:, 2:]
        size = priors[:, 2:] * np.exp(np.clip(offsets[best, 2:] * np.float32(v_size), -10.0, 4.0))
        corners = np.clip(np.concatenate([centre - size / 2, centre + size / 2], axis=-1), 0, 1)
        return scores >= det["score_threshold"], (corners[:, :2] + corners[:, 2:]) / 2


# ---- layers (NumPy twins of the Flax ones) -----------------------------------------------------


def _dense(x: np.ndarray, w: dict[str, np.ndarray], name: str) -> np.ndarray:
    return x @ w[f"{name}/kernel"] + w[f"{name}/bias"]


def _layer_norm(x: np.ndarray, w: dict[str, np.ndarray], name: str, eps: float) -> np.ndarray:
    """`flax.linen.LayerNorm` over the last axis (its fast variance E[x^2] - E[x]^2)."""
    mean = x.mean(-1, keepdims=True)
    var = np.maximum((x * x).mean(-1, keepdims=True) - mean * mean, 0.0)
    return (x - mean) / np.sqrt(var + np.float32(eps)) * w[f"{name}/scale"] + w[f"{name}/bias"]


def _conv(
    x: np.ndarray, w: dict[str, np.ndarray], name: str, stride: int, same: bool = False
) -> np.ndarray:
    """`flax.linen.Conv` of one (H, W, C) image, VALID or SAME padded (XLA's SAME: the output
    is ceil(size / stride), an odd padding pixel goes at the end), as one matrix product of the
    image patches."""
    kernel = w[f"{name}/kernel"]  # (kh, kw, C, O)
    kh, kw, c, o = kernel.shape
    if same:
        pads = []
        for size, k in zip(x.shape[:2], (kh, kw), strict=True):
            total = max((-(-size // stride) - 1) * stride + k - size, 0)
            pads.append((total // 2, total - total // 2))
        x = np.pad(x, (*pads, (0, 0)))
    patches = sliding_window_view(x, (kh, kw), axis=(0, 1))[::stride, ::stride]
    ho, wo = patches.shape[:2]  # patches: (Ho, Wo, C, kh, kw)
    cols = patches.transpose(0, 1, 3, 4, 2).reshape(ho * wo, kh * kw * c)
    return (cols @ kernel.reshape(kh * kw * c, o)).reshape(ho, wo, o) + w[f"{name}/bias"]


def _separable(
    x: np.ndarray, w: dict[str, np.ndarray], name: str, stride: int, activate: bool = False
) -> np.ndarray:
    """`detector.SeparableConv`: depthwise 3x3 (padding 1) + ReLU6, pointwise 1x1 (+ ReLU6)."""
    kernel, bias = w[f"{name}/depthwise/kernel"], w[f"{name}/depthwise/bias"]  # (3, 3, C), (C,)
    h, wd, _ = x.shape
    ho, wo = -(-h // stride), -(-wd // stride)
    xp = np.pad(x, ((1, 1), (1, 1), (0, 0)))
    out = bias
    for i in range(3):
        for j in range(3):
            window = xp[
                i : i + (ho - 1) * stride + 1 : stride, j : j + (wo - 1) * stride + 1 : stride
            ]
            out = out + window * kernel[i, j]
    out = _dense(_relu6(out), w, f"{name}/pointwise")
    return _relu6(out) if activate else out


def _relu6(x: np.ndarray) -> np.ndarray:
    return np.clip(x, 0.0, 6.0)
