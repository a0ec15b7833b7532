"""Run-directory rules: a fresh run never lands on an earlier run's results, resume needs a
checkpoint, and overwrite never clears a directory that is not a run's."""

from pathlib import Path

import jax.numpy as jnp
import pytest

from mjx_reach.checkpoint import CheckpointSaver, checkpoint_dir, latest_step
from mjx_reach.run_dir import RUN_MARKER, RunDirError, prepare_run_dir


def save(directory: Path, steps) -> None:
    """Checkpoints of a tiny state at `steps` in `directory`."""
    with CheckpointSaver(directory) as saver:
        for step in steps:
            saver.save(step, {"x": jnp.full((2,), float(step))}, {"step": step})


def test_prepare_run_dir_fresh_refuse_overwrite(tmp_path):
    logdir = tmp_path / "run"
    assert prepare_run_dir(logdir) == logdir.absolute()
    assert (logdir / RUN_MARKER).exists()
    prepare_run_dir(logdir)  # only the marker: still empty
    save(checkpoint_dir(logdir), [1])
    (logdir / "metrics.csv").write_text("step,x\n1,2\n")
    with pytest.raises(RunDirError, match=r"already holds \[checkpoints, metrics\.csv\]"):
        prepare_run_dir(logdir)
    prepare_run_dir(logdir, overwrite=True)
    assert [p.name for p in logdir.iterdir()] == [RUN_MARKER]


def test_prepare_run_dir_resume(tmp_path):
    logdir = tmp_path / "run"
    with pytest.raises(RunDirError, match="Cannot resume"):
        prepare_run_dir(logdir, resume=True)
    prepare_run_dir(logdir)
    (logdir / "metrics.csv").write_text("step\n")
    with pytest.raises(RunDirError, match="Cannot resume: no checkpoint"):
        prepare_run_dir(logdir, resume=True)
    save(checkpoint_dir(logdir), [3])
    assert prepare_run_dir(logdir, resume=True) == logdir.absolute()
    assert latest_step(checkpoint_dir(logdir)) == 3
    with pytest.raises(RunDirError, match="contradict"):
        prepare_run_dir(logdir, overwrite=True, resume=True)


def test_prepare_run_dir_never_clears_a_foreign_dir(tmp_path):
    (tmp_path / "thesis.tex").write_text("precious")
    with pytest.raises(RunDirError, match="does not look like a run directory"):
        prepare_run_dir(tmp_path, overwrite=True)
    assert (tmp_path / "thesis.tex").read_text() == "precious"
