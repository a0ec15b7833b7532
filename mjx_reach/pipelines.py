"""What each training pipeline observes and how it encodes it (paper: "Pipeline", Fig. 7).

A pipeline names the observation fields the agent sees (and so the replay buffer stores), whether
the env must render, and the encoder module that turns those fields into features for SAC.
`state` is the paper's "cheating" baseline: joint angles + the privileged ball position.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import flax.linen as nn

from mjx_reach import networks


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


PIPELINES: dict[str, Pipeline] = {
    "state": Pipeline(
        name="state",
        obs_keys=("joints", "target"),
        render=False,
        make_encoder=lambda: networks.ConcatEncoder(keys=("joints", "target")),
    ),
}


def get_pipeline(name: str) -> Pipeline:
    """The pipeline called `name`, or a ValueError listing the known ones."""
    if name not in PIPELINES:
        raise ValueError(f"unknown pipeline {name!r}; choose one of {sorted(PIPELINES)}")
    return PIPELINES[name]
