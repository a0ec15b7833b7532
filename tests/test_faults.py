"""Faults a run must survive with one clear line, or exactly: corrupt checkpoints, a killed run,
a finished run resumed, flags that contradict the saved run, an unwritable --logdir, NaNs.

One tiny CLI run (2 envs, epochs of 50 steps, a checkpoint per epoch) is shared; copies of it
are damaged. Where the terminal or a kill matters `train.py` runs in a subprocess (the asyncio
leftovers of an aborted Orbax read would print there). The tiny run builds test_cli's programs
(episodes, seeds and checkpoints are not in them), so through the suite's compile cache
(conftest) they are compiled once for both files, the killed run and its resume.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_cli import ROOT, assert_user_error, cli, train

from mjx_reach import checkpoint, launch, runs, training

TINY = [
    "--num-envs", "2",
    "--seeds", "2",
    "--episodes", "4",
    "--steps-per-epoch", "50",
    "--batch-size", "8",
    "--updates-per-step", "1",
    "--checkpoint-every", "1",
    "--keep-checkpoints", "5",
    # No greedy evaluation at the end (nothing here reads it): one program fewer to trace in
    # each run; the init and epoch stay test_cli's, which the suite's compile cache holds.
    "--eval-episodes", "0",
    "--buffer-size", "1000",  # as test_cli's TINY: the CPU preset's 1e6 is slow at XLA level 0
]  # fmt: skip


@pytest.fixture(autouse=True)
def _in_tmp_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A finished tiny CLI run of 2 seeds and 4 episodes (2 envs, epochs of 50 steps), a
    checkpoint each epoch, all kept."""
    logdir = tmp_path_factory.mktemp("faults") / "run"
    # In this process (no interpreter to start); the runs that damage or kill it are apart.
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert train.main([str(a) for a in (*TINY, "--logdir", logdir)]) == 0
    return logdir


def _steps(run: Path) -> list[int]:
    return sorted(int(p.name) for p in checkpoint.checkpoint_dir(run).iterdir() if p.name.isdigit())


def _copy(run: Path, dest: Path) -> tuple[Path, Path]:
    """A copy of `run` and the state folder of its latest checkpoint."""
    shutil.copytree(run, dest)
    return dest, checkpoint.checkpoint_dir(dest) / str(_steps(dest)[-1]) / "state"


def _halve(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _halve_data(state: Path) -> None:
    for path in state.rglob("*"):
        if path.is_file() and path.parent.name == "d":
            _halve(path)


def _scramble_manifest(state: Path) -> None:
    manifest = state / "manifest.ocdbt"
    manifest.write_bytes(np.random.default_rng(0).bytes(manifest.stat().st_size))


def _env() -> dict[str, str]:
    """The test process's environment (the suite's compile cache included), without the
    traceback switch."""
    return {k: v for k, v in os.environ.items() if k != train.DEBUG_VARIABLE}


def _interrupt(logdir: Path, started, signum: int, *flags: str) -> tuple[int, str]:
    """A tiny train.py run into `logdir` in a process of its own, sent `signum` once
    `started()` holds: its exit code and stderr (a file, so a full pipe cannot stall it)."""
    err_path = logdir.parent / f"{logdir.name}.err"
    with open(err_path, "w") as err:
        proc = subprocess.Popen(
            [sys.executable, str(ROOT / "train.py"), *TINY, *flags, "--logdir", str(logdir)],
            cwd=ROOT,
            env=_env(),
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
        try:
            while not started() and proc.poll() is None:
                time.sleep(0.01)
            proc.send_signal(signum)
        finally:
            proc.wait(timeout=900)
    return proc.returncode, err_path.read_text()


def _train_py(*argv: str | Path) -> subprocess.CompletedProcess:
    command = [sys.executable, str(ROOT / "train.py"), *map(str, argv)]
    return subprocess.run(
        command, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=900
    )


@pytest.mark.parametrize(
    ("damage", "command"),
    [
        pytest.param(_halve_data, "eval", id="data-files-halved-eval"),
        pytest.param(_scramble_manifest, "resume", id="random-manifest-resume"),
        pytest.param(
            lambda state: shutil.rmtree(state / "ocdbt.process_0"), "eval", id="no-ocdbt-eval"
        ),
    ],
)
def test_corrupt_checkpoint_is_one_line_and_left_as_it_was(tiny_run, tmp_path, damage, command):
    run, state = _copy(tiny_run, tmp_path / "run")
    damage(state)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    if command == "eval":
        result = _train_py("eval", "--checkpoint", run, "--episodes", "2")
    else:
        result = _train_py("--resume", "--logdir", run)

    assert result.returncode == 2, result.stderr[-2000:]
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr[-2000:]
    previous = _steps(run)[-2]  # the way back the message names
    assert_user_error(2, result.stderr, "corrupt", str(state.parent), f"--step {previous}")
    # Nothing was written or deleted: the damaged checkpoint and the good ones are as they were.
    after = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    changed = [p for p in before if after.get(p) != before[p]]
    assert not changed and set(after) == set(before), changed


def _final_state(run: Path) -> training.TrainState:
    ckpt = checkpoint.checkpoint_dir(run)
    config = checkpoint.load_config(ckpt)
    state, step = runs.restore_run(ckpt, runs.trainer_from_json(config, run), config)
    assert step == _steps(run)[-1]
    return state


def _raw(tree):
    """Typed PRNG keys as their key data, so the comparison is of every bit."""
    is_key = lambda x: jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)  # noqa: E731
    return jax.tree.map(lambda x: jax.random.key_data(x) if is_key(x) else x, tree)


def test_killed_run_resumes_to_the_uninterrupted_state(capsys, tiny_run, tmp_path):
    logdir = tmp_path / "killed"
    first = checkpoint.checkpoint_dir(logdir) / "1"
    # At once after the first checkpoint.
    returncode, _ = _interrupt(logdir, first.is_dir, signal.SIGKILL)
    assert first.is_dir() and returncode == -signal.SIGKILL, "not killed mid-run"

    # In this process (the kill was the other's); --eval-episodes is not the run's but the call's.
    code, _, err = cli(capsys, "--resume", "--logdir", logdir, "--eval-episodes", "0")

    assert code == 0, err
    chex.assert_trees_all_equal(_raw(_final_state(logdir)), _raw(_final_state(tiny_run)))


def test_a_terminated_run_saves_its_epoch_and_resumes_to_the_uninterrupted_state(
    capsys, tiny_run, tmp_path
):
    # As `timeout` or a job scheduler ends a run: SIGTERM once an epoch has been logged. With no
    # periodic checkpoints, the only save is the one the signal asks for. The greedy evaluation's
    # program is then compiling on its thread: the process must wait for it, not abort (134).
    logdir = tmp_path / "terminated"
    metrics = logdir / "metrics.csv"
    logged = lambda: metrics.exists() and len(metrics.read_text().splitlines()) >= 2  # noqa: E731
    returncode, err = _interrupt(
        logdir, logged, signal.SIGTERM, "--checkpoint-every", "0", "--eval-episodes", "2"
    )
    saved = _steps(logdir)

    assert returncode == 128 + signal.SIGTERM, err
    assert "Traceback" not in err, err
    assert "stopped by SIGTERM" in err and f"--resume --logdir {logdir}" in err, err
    assert len(saved) == 1 and saved[0] < _steps(tiny_run)[-1], saved  # mid-run, one save
    code, _, err = cli(capsys, "--resume", "--logdir", logdir, "--eval-episodes", "0")
    assert code == 0, err
    chex.assert_trees_all_equal(_raw(_final_state(logdir)), _raw(_final_state(tiny_run)))


def test_resuming_a_finished_run_says_so(capsys, tiny_run, tmp_path):
    run, _ = _copy(tiny_run, tmp_path / "run")
    code, out, err = cli(capsys, "--resume", "--logdir", run)
    assert code == 0, err
    assert "is finished" in out and "--episodes N" in out and "Traceback" not in err
    assert _steps(run) == _steps(tiny_run)  # nothing saved


def test_resume_removes_the_folders_of_unfinished_saves_and_nothing_else(
    capsys, tiny_run, tmp_path
):
    """A run killed while saving leaves Orbax's temporary folder; resume deletes it, says so, and
    leaves every other entry (a look-alike file, a folder of another name) as it was."""
    run, _ = _copy(tiny_run, tmp_path / "run")
    ckpt = checkpoint.checkpoint_dir(run)
    unfinished = ckpt / "5.orbax-checkpoint-tmp-1767225600"
    (unfinished / "state").mkdir(parents=True)
    (unfinished / "state" / "manifest.ocdbt").write_bytes(b"half")
    keep = [ckpt / "notes", ckpt / "6.orbax-checkpoint-tmp-0.txt", run / "7.orbax-checkpoint-tmp-1"]
    keep[0].mkdir()
    for path in keep[1:]:
        path.write_text("not a save")
    before = sorted(p for p in run.rglob("*") if not p.is_relative_to(unfinished))

    code, out, err = cli(capsys, "--resume", "--logdir", run)

    assert code == 0, err
    assert f"removed {unfinished}: a save that never finished" in out
    assert not unfinished.exists()
    assert sorted(run.rglob("*")) == before


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--pipeline", "image"], ["--pipeline"]),
        (["--num-envs=4", "--backup-entropy", "False"], ["--num-envs", "--backup-entropy"]),
        (["--curl.encoder", "curl"], ["--curl"]),
    ],
)
def test_resume_refuses_flags_that_would_not_apply(capsys, tiny_run, flags, named):
    code, _, err = cli(capsys, "--resume", "--logdir", tiny_run, *flags)
    assert_user_error(code, err, "--resume", *named)


@pytest.mark.parametrize(
    "where", [lambda tmp: tmp / "a_file" / "run", lambda tmp: Path("/proc/mjx_reach/run")]
)
def test_unwritable_logdir_is_one_line(capsys, tmp_path, where):
    (tmp_path / "a_file").write_text("not a folder")
    logdir = where(tmp_path)
    code, _, err = cli(capsys, *TINY, "--logdir", logdir)
    assert_user_error(code, err, "Cannot write the run directory", str(logdir))


def test_non_finite_parameters_stop_the_run_and_keep_the_last_good_checkpoint(
    capsys, tmp_path, monkeypatch
):
    """A NaN put into the actor's parameters before epoch 2 (the losses stay 0: the tiny run
    never updates, so only the parameter norm can see it). Put there by the host, so the epoch
    stays the tiny run's program, which the suite's compile cache holds."""
    epoch_program = launch.Launch.epoch_program

    def poisoned(self):
        program, calls = epoch_program(self), itertools.count(1)

        def run(state, target):
            if next(calls) == 2:  # a product keeps each array's device and sharding
                actor = jax.tree.map(lambda p: p * jnp.nan, state.agent.actor_params)
                state = state.replace(agent=state.agent.replace(actor_params=actor))
            return program(state, target)

        return run

    monkeypatch.setattr(launch.Launch, "epoch_program", poisoned)
    logdir = tmp_path / "nan"
    code, _, err = cli(capsys, *TINY, "--logdir", logdir)

    err = err[err.index("error: ") :]  # after the progress bar
    assert_user_error(code, err, "epoch 2", "train/param_norm", "last good checkpoint is epoch 1")
    ckpt = checkpoint.checkpoint_dir(logdir)
    assert sorted(p.name for p in ckpt.iterdir()) == ["1"]  # the bad state never saved
    config = checkpoint.load_config(ckpt)
    state, _ = runs.restore_run(ckpt, runs.trainer_from_json(config, logdir), config)
    chex.assert_tree_all_finite(state.agent.actor_params)


def test_a_held_seeds_nan_step_means_are_not_a_divergence(tmp_path):
    held = {"train/held": np.array([1.0, 0.0]), "train/critic_loss": np.array([np.nan, 0.5])}
    with checkpoint.CheckpointSaver(tmp_path / "ckpt") as saver:
        launch.check_finite(held, epoch=3, saver=saver)  # seed 0 is held: nothing raised
        diverged = {**held, "train/actor_loss": np.array([0.1, np.inf])}
        with pytest.raises(
            FloatingPointError, match=r"train/actor_loss not finite \(seed index 1\)"
        ):
            launch.check_finite(diverged, epoch=3, saver=saver)
