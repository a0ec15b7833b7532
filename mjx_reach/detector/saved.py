"""A trained detector on disk: `save_detector` writes one, `load_detector` reads it back.

A detector directory is the `--out DIR` of `python -m mjx_reach.detector train`: an Orbax
checkpoint of the parameters in `DIR/checkpoints`, saved with the model and inference settings
(all a `Detector` needs) and what the run adds (its fit and data settings, steps, batch size).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax

from mjx_reach import checkpoint
from mjx_reach.detector.config import (
    DataConfig,
    DetectorConfig,
    FitConfig,
    InferenceConfig,
    ModelConfig,
)
from mjx_reach.detector.model import Detector, init_params

TRAIN_HINT = "python -m mjx_reach.detector train --out DIR"
"""How to make a detector directory (quoted by every message about a missing one)."""
_SECTIONS = {
    "model": ModelConfig,
    "fit": FitConfig,
    "inference": InferenceConfig,
    "data": DataConfig,
}


def save_detector(directory: str | Path, detector: Detector, step: int = 0, **info: Any) -> None:
    """Write `detector` (and JSON-able `info`) as the detector checkpoint of `directory`,
    readable by `load_detector`. `directory` must not hold a checkpoint at `step` yet."""
    config = {
        "model": dataclasses.asdict(detector.model),
        "inference": dataclasses.asdict(detector.inference),
        **info,
    }
    with checkpoint.CheckpointSaver(checkpoint.checkpoint_dir(directory), max_to_keep=1) as saver:
        saver.save(step, {"params": detector.params}, config)


def load_detector(directory: str | Path) -> Detector:
    """The detector trained into `directory` (the `--out` of `train`).

    Raises:
      CheckpointError: no detector checkpoint there (the message says how to train one).
    """
    ckpt = checkpoint.checkpoint_dir(directory)
    try:
        cfg = _config(checkpoint.load_config(ckpt))
        abstract = {"params": jax.eval_shape(lambda: init_params(cfg.model, jax.random.key(0)))}
        state, _, _ = checkpoint.restore(ckpt, checkpoint.abstract_state(abstract))
    except (checkpoint.CheckpointError, KeyError, TypeError) as e:
        raise checkpoint.CheckpointError(
            f"No usable detector checkpoint in {Path(directory).absolute()} ({e}). Fix: train "
            f"one with `{TRAIN_HINT}` (DIR = {directory})."
        ) from e
    return Detector(cfg.model, state["params"], cfg.inference)


def saved_config(directory: str | Path) -> DetectorConfig:
    """The whole config of the detector run in `directory`: its model and inference settings,
    and the fit and data settings it was trained with where the run recorded them (defaults
    where not, e.g. for a detector copied into a training run)."""
    return _config(checkpoint.load_config(checkpoint.checkpoint_dir(directory)))


def _config(raw: dict[str, Any]) -> DetectorConfig:
    # Detectors saved before the config was nested hold one flat "detector" dict of every field.
    if "detector" in raw:
        flat = dict(raw["detector"])
        names = {s: {f.name for f in dataclasses.fields(c)} for s, c in _SECTIONS.items()}
        raw = {s: {k: flat.pop(k) for k in list(flat) if k in names[s]} for s in _SECTIONS}
        raw["model"].update(flat)  # what is left is unknown: refused with the model's fields
    sections = {s: raw.get(s, {}) for s in _SECTIONS}
    sections["model"] = raw["model"]  # the parameters' shapes: no default stands in for it
    return DetectorConfig(
        **{s: checkpoint.config_from_json(c, sections[s]) for s, c in _SECTIONS.items()}
    )
