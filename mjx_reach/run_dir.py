"""The rules of a run directory: where a run writes, and when it may clear or continue one.

A shell helper (it does I/O). Layout of a run directory::

    <logdir>/
      .mjx_reach_run           marker: this directory is a run directory (may be cleared)
      config.json              the run's configs (`runs.configs_to_json`)
      metrics.csv, events.*    logs (`mjx_reach.logs`)
      detector/                the boxes and pixel pipelines' copy of their detector
      checkpoints/             `checkpoint.checkpoint_dir(logdir)`, written by `checkpoint.py`
        <step>/                one checkpoint, e.g. checkpoints/20000/
          state/               the pytree (Orbax StandardSave: OCDBT/zarr, zstd-compressed)
          config/metadata      the config dict as JSON (Orbax JsonSave)
        <step>.orbax-checkpoint-tmp-*   a save in progress or interrupted: ignored by readers,
                                        deleted on resume (`checkpoint.remove_unfinished_saves`)
"""

from __future__ import annotations

import shutil
from pathlib import Path

from mjx_reach.checkpoint import CHECKPOINT_SUBDIR, PathLike, checkpoint_dir, latest_step
from mjx_reach.checkpoint_checks import CheckpointError, listing

RUN_MARKER = ".mjx_reach_run"
# Entries that mark a directory as a run directory, which `overwrite=True` may clear.
_RUN_ENTRIES = (RUN_MARKER, CHECKPOINT_SUBDIR, "metrics.csv")


class RunDirError(CheckpointError):
    """A run directory cannot be used as asked (fresh run into old results, resume from nothing)."""


def prepare_run_dir(logdir: PathLike, overwrite: bool = False, resume: bool = False) -> Path:
    """Make `logdir` ready for a run, never overwriting a previous run's results silently.

    - fresh run (`resume=False`): `logdir` must be missing or empty; with `overwrite=True` a
      previous run's directory (one with a `.mjx_reach_run` marker, `checkpoints/` or
      `metrics.csv`) is emptied first. A non-empty directory that does not look like a run
      directory is never deleted.
    - `resume=True`: `logdir` must hold a checkpoint in `checkpoints/`; nothing is deleted.

    Returns:
        `logdir` as an absolute path, existing and marked as a run directory.

    Raises:
        RunDirError: as above, or both `overwrite` and `resume` are set.
    """
    path = Path(logdir).absolute()
    if overwrite and resume:
        raise RunDirError(
            "--overwrite (overwrite=True) and --resume (resume=True) contradict each other: "
            f"choose one (--resume continues the run in {path}, --overwrite deletes it)."
        )
    if resume:
        if latest_step(checkpoint_dir(path)) is None:
            raise RunDirError(
                f"Cannot resume: no checkpoint in {checkpoint_dir(path)}. Fix: check --logdir, or "
                "start a fresh run without --resume (resume=True), with --overwrite "
                "(overwrite=True) to clear old logs."
            )
        return path
    try:
        _prepare_fresh(path, overwrite)
    except OSError as e:  # a folder that cannot be made or written (read-only, under /proc, ...)
        raise RunDirError(
            f"Cannot write the run directory {path} ({e.strerror or type(e).__name__}). Fix: "
            "choose a run directory in a folder you can write to."
        ) from e
    return path


def _prepare_fresh(path: Path, overwrite: bool) -> None:
    """`prepare_run_dir` of a fresh run (`path` absolute)."""
    if path.exists() and not path.is_dir():
        raise RunDirError(
            f"The run directory {path} exists and is not a directory: choose another."
        )
    entries = (
        sorted(p.name for p in path.iterdir() if p.name != RUN_MARKER) if path.is_dir() else []
    )
    if entries and not overwrite:
        raise RunDirError(
            f"The run directory {path} already holds {listing(entries)} from an earlier run. Fix: "
            "pass --overwrite (overwrite=True) to delete it or choose another directory; a "
            "train.py run is continued with --resume (resume=True)."
        )
    if entries:
        _refuse_to_clear(path, entries)
        for name in entries:
            child = path / name
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    path.mkdir(parents=True, exist_ok=True)
    (path / RUN_MARKER).touch()


def _refuse_to_clear(path: Path, entries: list[str]) -> None:
    """Refuse to delete a directory that is not (only) a previous run's output."""
    home, cwd = Path.home().absolute(), Path.cwd().absolute()
    if path in (Path(path.anchor), home) or path == cwd or path in cwd.parents:
        raise RunDirError(
            f"Refusing to clear {path} (the filesystem root, your home or the working directory "
            "or one of its parents) even with --overwrite (overwrite=True). Fix: use a dedicated "
            "run directory."
        )
    if not any((path / name).exists() for name in _RUN_ENTRIES):
        raise RunDirError(
            f"Refusing to clear {path} with --overwrite (overwrite=True): it holds "
            f"{listing(entries)} but no {RUN_MARKER} marker, {CHECKPOINT_SUBDIR}/ or metrics.csv, "
            "so it does not look like a run directory. Fix: choose another directory, or empty "
            "it yourself."
        )
