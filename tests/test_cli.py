"""train.py in-process: flag validation, run-directory safety, eval's error paths, train -> eval.

`train.main(argv)` returns 2 and prints `error: ...` to stderr on a user error (tyro itself exits
with 2 on a flag it cannot parse). One tiny CLI run (2 envs, 2 episodes, a checkpoint per epoch)
is shared by the eval tests. With the CPU preset's min_replay_size it never updates SAC: these
tests are about the shell; tests/test_training.py covers learning.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from mjx_reach import logs, randomize, runs
from mjx_reach.detector.config import ModelConfig
from mjx_reach.detector.model import Detector, init_params
from mjx_reach.detector.saved import save_detector

ROOT = Path(__file__).resolve().parents[1]


def _import_train():
    if "train" in sys.modules:
        return sys.modules["train"]
    spec = importlib.util.spec_from_file_location("train", ROOT / "train.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["train"] = module  # tyro and dataclasses look the module up by name
    spec.loader.exec_module(module)
    return module


train = _import_train()

TINY = [
    "--num-envs", "2",
    "--episodes", "2",
    "--steps-per-epoch", "50",
    "--batch-size", "8",
    "--updates-per-step", "1",
    "--checkpoint-every", "1",
]  # fmt: skip


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    """`train.main(argv)`: its exit code, stdout and stderr."""
    code = train.main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def assert_user_error(code: int, err: str, *words: str) -> None:
    """Exit 2 with one `error:` line that names every word (flag names with - or _)."""
    assert code == 2, err
    assert err.startswith("error: "), err
    assert "Traceback" not in err, err
    text = err.replace("_", "-")
    missing = [w for w in words if w.replace("_", "-") not in text]
    assert not missing, f"{missing} not in {err!r}"


@pytest.fixture(autouse=True)
def _in_tmp_path(tmp_path, monkeypatch):
    # A run without --logdir writes runs/<name> into the working directory: keep it in tmp_path.
    monkeypatch.chdir(tmp_path)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A finished tiny CLI run of 2 seeds: 2 epochs of 50 steps, checkpoints 1 and 2."""
    logdir = tmp_path_factory.mktemp("cli") / "run"
    code = train.main([*TINY, "--seeds", "2", "--seed", "5", "--logdir", str(logdir)])
    assert code == 0
    return logdir


def _broken_copy(run: Path, dest: Path) -> tuple[Path, Path]:
    """A copy of `run` and the state folder of its latest checkpoint."""
    shutil.copytree(run, dest)
    steps = sorted(int(p.name) for p in (dest / "checkpoints").iterdir() if p.name.isdigit())
    return dest, dest / "checkpoints" / str(steps[-1]) / "state"


# --- train: bad flags ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--num-envs", "0"], ["num-envs", "0"]),
        (["--episodes", "0"], ["episodes", "0"]),
        (["--demos", "-1"], ["demos", "-1"]),
        (["--demo-fraction", "1.5"], ["demo-fraction", "1.5"]),
        (["--batch-size", "0"], ["--batch-size", "0"]),
        (["--updates-per-step", "0"], ["--updates-per-step", "0"]),
        (["--steps-per-epoch", "0"], ["steps-per-epoch", "0"]),
        (["--checkpoint-every", "-1"], ["--checkpoint-every", "-1"]),
        (["--keep-checkpoints", "0"], ["--keep-checkpoints", "0"]),
        (["--init-alpha", "0"], ["--init-alpha", "0"]),
        (["--bc-weight", "0.5"], ["--bc-weight", "--demo-mode separate"]),
        (["--bc-weight", "-1", "--demos", "4", "--demo-mode", "separate"], ["--bc-weight -1"]),
        (["--pipeline", "boxes"], ["boxes", "--detector DIR", "python -m mjx_reach.detector"]),
        (
            ["--pipeline", "pixel", "--detector", "no_detector_here"],
            ["no_detector_here", "python -m mjx_reach.detector train"],
        ),
        (["--randomize", "default"], ["--randomize", "state pipeline"]),
        (["--pipeline", "curl", "--randomize", "default", "--randomize-scale", "-1"], ["scale"]),
    ],
)
def test_train_rejects_bad_values(capsys, tmp_path, flags, words):
    logdir = tmp_path / "run"
    code, _, err = cli(capsys, *flags, "--logdir", logdir)

    assert_user_error(code, err, *words)
    # Rejected before touching the disk: no run directory made for a command that never ran.
    assert not logdir.exists()
    assert not (tmp_path / "runs").exists()


def test_bad_value_with_overwrite_keeps_the_old_run(capsys, tmp_path):
    logdir = tmp_path / "run"
    logdir.mkdir()
    (logdir / "metrics.csv").write_text("step\n1\n")

    code, _, err = cli(capsys, "--num-envs", "0", "--overwrite", "--logdir", logdir)

    assert_user_error(code, err, "num-envs")
    assert (logdir / "metrics.csv").read_text() == "step\n1\n"


@pytest.mark.parametrize(
    ("pipeline", "capacity"),
    [("curl", runs.PIXEL_BUFFER_SIZE), ("image", runs.PIXEL_BUFFER_SIZE), ("pixel", None)],
)
def test_replay_capacity_is_cut_only_where_frames_are_stored(pipeline, capacity):
    args = train.TrainArgs(pipeline=pipeline, detector=Path("det") if pipeline == "pixel" else None)
    _, _, sac_config = train.build_configs(args)
    preset = runs.default_sac_config().buffer_size
    assert sac_config.buffer_size == (preset if capacity is None else capacity)


@pytest.mark.parametrize(
    ("flags", "target"),
    [
        ({}, None),
        ({"bc_weight": 10.0}, runs.BC_TARGET_ENTROPY),
        ({"bc_weight": 10.0, "target_entropy": -9.0}, -9.0),
    ],
)
def test_behaviour_cloning_lowers_the_entropy_target_unless_given(flags, target):
    args = train.TrainArgs(demos=4, demo_mode="separate", **flags)
    _, _, sac_config = train.build_configs(args)
    assert sac_config.target_entropy == target


def test_randomize_flags_give_the_env_its_ranges():
    args = train.TrainArgs(pipeline="curl", randomize="default", randomize_scale=1.5)
    _, env_config, _ = train.build_configs(args)
    assert env_config.randomize == randomize.PRESETS["default"].scaled(1.5)
    clean = train.eval_env_config(train.EvalArgs(checkpoint=Path("run")), env_config)
    assert clean == dataclasses.replace(env_config, randomize=randomize.RandomizeConfig())
    light = train.EvalArgs(checkpoint=Path("run"), randomize="train", randomize_only=("light",))
    assert train.eval_env_config(light, env_config).randomize == env_config.randomize.only(
        ["light"]
    )


def test_eval_under_randomisation_needs_frames(capsys, tiny_run):
    code, _, err = cli(capsys, "eval", "--checkpoint", tiny_run, "--randomize", "default")
    assert_user_error(code, err, "--randomize", "state pipeline")


def test_train_rejects_unknown_pipeline(capsys):
    with pytest.raises(SystemExit) as exc:
        train.main(["--pipeline", "nope"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "nope" in err and "pipeline" in err


# --- train: run directories ----------------------------------------------------------------------


def test_resume_needs_logdir(capsys):
    code, _, err = cli(capsys, "--resume")
    assert_user_error(code, err, "--resume", "--logdir")


def test_resume_from_a_run_without_checkpoints(capsys, tmp_path):
    logdir = tmp_path / "empty"
    logdir.mkdir()
    code, _, err = cli(capsys, "--resume", "--logdir", logdir)
    assert_user_error(code, err, "no checkpoint", str(logdir))


def test_resume_and_overwrite_contradict(capsys, tmp_path):
    code, _, err = cli(capsys, "--resume", "--overwrite", "--logdir", tmp_path)
    assert_user_error(code, err, "overwrite", "resume")


def test_fresh_run_refuses_an_earlier_run_dir(capsys, tmp_path):
    logdir = tmp_path / "run"
    logdir.mkdir()
    (logdir / "metrics.csv").write_text("step\n1\n")

    code, _, err = cli(capsys, *TINY, "--logdir", logdir)

    assert_user_error(code, err, str(logdir), "metrics.csv", "overwrite", "resume")
    assert (logdir / "metrics.csv").read_text() == "step\n1\n"


# --- eval: bad input -----------------------------------------------------------------------------


def test_eval_missing_checkpoint_dir(capsys, tmp_path):
    missing = tmp_path / "nowhere"
    code, _, err = cli(capsys, "eval", "--checkpoint", missing)
    assert_user_error(code, err, str(missing), "does not exist")


def test_eval_empty_checkpoint_dir(capsys, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = cli(capsys, "eval", "--checkpoint", empty)
    assert_user_error(code, err, str(empty), "no checkpoint")


def test_eval_rejects_zero_episodes(capsys, tmp_path):
    code, _, err = cli(capsys, "eval", "--checkpoint", tmp_path, "--episodes", "0")
    assert_user_error(code, err, "--episodes", "0")


def test_eval_refuses_to_overwrite_a_video(capsys, tiny_run, tmp_path):
    video = tmp_path / "reach.mp4"
    video.write_bytes(b"keep me")

    code, _, err = cli(capsys, "eval", "--checkpoint", tiny_run, "--video", video)

    assert_user_error(code, err, str(video), "--overwrite")
    assert video.read_bytes() == b"keep me"


def test_eval_unknown_step(capsys, tiny_run):
    code, _, err = cli(capsys, "eval", "--checkpoint", tiny_run, "--step", "7")
    assert_user_error(code, err, "step 7", "[1, 2]")


def _largest_file(state: Path) -> Path:
    return max((p for p in state.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.mark.parametrize(
    "corrupt",
    [
        pytest.param(lambda state: _truncate(_largest_file(state)), id="truncated-array-data"),
        pytest.param(lambda state: _largest_file(state).unlink(), id="deleted-array-data"),
        pytest.param(lambda state: _truncate(state / "_METADATA"), id="truncated-metadata"),
        pytest.param(lambda state: (state / "manifest.ocdbt").unlink(), id="deleted-manifest"),
    ],
)
def test_eval_corrupt_checkpoint(capsys, tiny_run, tmp_path, corrupt):
    run, state = _broken_copy(tiny_run, tmp_path / "run")
    corrupt(state)

    code, out, err = cli(capsys, "eval", "--checkpoint", run, "--episodes", "2")

    # Names the broken checkpoint and the way back: the previous one (step 1).
    assert_user_error(code, err, "corrupt", str(state.parent), "step=1")
    assert "success rate" not in out


def test_eval_of_a_run_saved_by_another_version(capsys, tiny_run, tmp_path):
    """A checkpoint whose config carries another CONFIG_VERSION (its nets may have other input
    sizes) is refused with a message, not a shape error from deep in the restore."""
    run, state = _broken_copy(tiny_run, tmp_path / "run")
    meta = state.parent / "config" / "metadata"
    config = json.loads(meta.read_text())
    meta.write_text(json.dumps({**config, "version": 1}))

    code, out, err = cli(capsys, "eval", "--checkpoint", run, "--episodes", "2")

    assert_user_error(code, err, "version", "another version of mjx_reach")
    assert "success rate" not in out


# --- train -> eval -------------------------------------------------------------------------------


def test_tiny_run_writes_checkpoints_and_logs(tiny_run):
    assert sorted(p.name for p in (tiny_run / "checkpoints").iterdir()) == ["1", "2"]
    for name in ("config.json", "metrics.csv", "success.png"):
        assert (tiny_run / name).stat().st_size > 0, name
    # Two seeds: the mean under each key, and the episode figures of each seed beside it.
    columns = logs.read_metrics(tiny_run / "metrics.csv")
    rates = logs.seed_values(columns, "episode/success_rate")
    assert rates.shape == (2, 2)  # 2 epochs x 2 seeds
    np.testing.assert_allclose(columns["episode/success_rate"], rates.mean(axis=1), atol=1e-6)
    assert logs.seed_values(columns, "episodes")[-1].min() >= 2  # the run ran until both had


def test_eval_reports_success_and_writes_a_video(capsys, tiny_run, tmp_path):
    video = tmp_path / "reach.mp4"

    code, out, err = cli(
        capsys, "eval", "--checkpoint", tiny_run, "--episodes", "2", "--video", video
    )

    assert code == 0, err
    # Each seed (5 and 6) on the same episodes, then their mean.
    for seed in (5, 6):
        assert f"(epoch 2): seed {seed}: success rate" in out, out
    assert "over 2 episodes" in out and "mean of 2 seeds: success rate" in out
    data = video.read_bytes()
    assert len(data) > 1000 and data[4:8] == b"ftyp"  # an MP4 container


def test_detector_run_is_evaluated_with_its_own_copy_of_the_detector(capsys, tmp_path):
    """A pixel run saves its detector in the run directory: eval works after the original
    detector folder is gone (or retrained), with the detector the run was trained with."""
    cfg = ModelConfig(width_mult=0.25)
    original = tmp_path / "det"
    save_detector(original, Detector(cfg, init_params(cfg, jax.random.key(0))))
    run = tmp_path / "pixel_run"
    pixel = ["--pipeline", "pixel", "--detector", original, "--logdir", run]
    code, _, err = cli(capsys, *TINY, "--episodes", "1", "--checkpoint-every", "0", *pixel)
    assert code == 0, err
    saved = json.loads((run / "config.json").read_text())["train"]["detector"]
    assert saved == runs.RUN_DETECTOR and (run / saved / "checkpoints").is_dir()

    shutil.rmtree(original)
    code, out, err = cli(capsys, "eval", "--checkpoint", run, "--episodes", "2")

    assert code == 0, err
    assert "success rate" in out and "over 2 episodes" in out
