"""train.py in-process: flag validation, run-directory safety, eval's error paths, train -> eval.

`train.main(argv)` returns 2 and prints `error: ...` to stderr on a user error (tyro itself exits
with 2 on a flag it cannot parse); the errors name the CLI's flags. One tiny CLI run (2 envs, 2
episodes, a checkpoint per epoch, a greedy evaluation of 2 episodes at the end) is shared by the
eval tests. With the CPU preset's min_replay_size it never updates SAC: these tests are about the
shell; tests/test_training.py covers learning.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import io
import json
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
import tyro

from mjx_reach import logs, randomize, runs
from mjx_reach.cli import EvalArgs, TrainArgs, TrainFlags, build_configs, eval_env_config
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
    "--eval-episodes", "2",
    # A replay of 1,000 transitions, not the CPU preset's 1e6 (these runs never update SAC
    # either way): at the suite's XLA level 0, 200 steps of such a run took 32 s with 1e6 and 4 s
    # with 1,000 on 2 CPU cores.
    "--buffer-size", "1000",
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
def tiny_run_and_output(tmp_path_factory) -> tuple[Path, str]:
    """A finished tiny CLI run of 2 seeds (5 and 6; 2 epochs of 50 steps, checkpoints 1 and 2)
    and its stdout."""
    logdir = tmp_path_factory.mktemp("cli") / "run"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = train.main([*TINY, "--seeds", "2", "--seed", "5", "--logdir", str(logdir)])
    assert code == 0
    return logdir, out.getvalue()


@pytest.fixture(scope="module")
def tiny_run(tiny_run_and_output) -> Path:
    return tiny_run_and_output[0]


def _broken_copy(run: Path, dest: Path) -> tuple[Path, Path]:
    """A copy of `run` and the state folder of its latest checkpoint."""
    shutil.copytree(run, dest)
    steps = sorted(int(p.name) for p in (dest / "checkpoints").iterdir() if p.name.isdigit())
    return dest, dest / "checkpoints" / str(steps[-1]) / "state"


# --- train: bad flags ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--num-envs", "0"], ["--num-envs (TrainConfig.num_envs) must be >= 1, got 0"]),
        (["--episodes", "0"], ["--episodes (TrainConfig.episodes)", "0"]),
        (["--demos", "-1"], ["--demos (TrainConfig.demos)", "-1"]),
        (["--demo-fraction", "1.5"], ["--demo-fraction (TrainConfig.demo_fraction)", "1.5"]),
        (["--eval-episodes", "-1"], ["--eval-episodes", "-1"]),
        (["--batch-size", "0"], ["--batch-size", "0"]),
        (["--updates-per-step", "0"], ["--updates-per-step", "0"]),
        (["--steps-per-epoch", "0"], ["--steps-per-epoch (TrainConfig.steps_per_epoch)", "0"]),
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
        (["--pipeline", "curl", "--randomize-only", "camera"], ["only camera", "--randomize"]),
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
    args = TrainArgs(TrainFlags(pipeline=pipeline, detector="det" if pipeline == "pixel" else None))
    _, _, sac_config = build_configs(args)
    preset = runs.default_sac_config().buffer_size
    assert sac_config.buffer_size == (preset if capacity is None else capacity)


@pytest.mark.parametrize(
    ("flags", "target"),
    [
        ({}, runs.BC_TARGET_ENTROPY),  # state clones its separate demos by default
        ({"bc_weight": 0.0}, None),
        ({"bc_weight": 2.0}, runs.BC_TARGET_ENTROPY),
        ({"bc_weight": 10.0, "target_entropy": -9.0}, -9.0),
    ],
)
def test_behaviour_cloning_lowers_the_entropy_target_unless_given(flags, target):
    args = TrainArgs(TrainFlags(demos=4, demo_mode="separate"), **flags)
    _, _, sac_config = build_configs(args)
    assert sac_config.target_entropy == target


def test_pipeline_and_reward_alone_give_their_recipes_and_flags_win():
    pixel = TrainArgs(TrainFlags(pipeline="pixel", detector="det", demos=4, demo_mode="separate"))
    _, _, sac_config = build_configs(pixel)
    assert sac_config.bc_weight == runs.DEMO_BC_WEIGHT
    _, _, sac_config = build_configs(dataclasses.replace(pixel, bc_weight=0.0))
    assert sac_config.bc_weight == 0.0
    sparse = TrainArgs(TrainFlags(demos=4, demo_mode="separate"), reward="sparse")
    assert build_configs(sparse)[0].demo_fraction == runs.SPARSE_DEMO_FRACTION
    given = dataclasses.replace(sparse, train=dataclasses.replace(sparse.train, demo_fraction=0.3))
    assert build_configs(given)[0].demo_fraction == 0.3
    truth = TrainArgs(TrainFlags(pipeline="boxes-offset", true_boxes=True))
    assert build_configs(truth)[0].true_boxes and truth.train.detector is None


@pytest.mark.parametrize(
    ("argv", "asymmetric"),
    [
        (["--pipeline", "pixel", "--detector", "det"], True),  # the measured recipe
        (["--pipeline", "boxes", "--true-boxes"], True),
        (["--pipeline", "pixel", "--detector", "det", "--asymmetric-critic", "False"], False),
        (["--pipeline", "boxes-offset", "--true-boxes"], False),  # not measured there
        (["--pipeline", "curl"], False),
        (["--pipeline", "image", "--asymmetric-critic", "True"], True),
        ([], False),  # state observes the true state already
    ],
)
def test_the_critic_reads_the_true_state_by_default_where_measured(argv, asymmetric):
    args = tyro.cli(TrainArgs, args=argv)
    assert build_configs(args)[0].asymmetric_critic is asymmetric


@pytest.mark.parametrize(
    ("argv", "n_step"),
    [
        (["--pipeline", "boxes", "--detector", "det"], 3),  # the measured recipe
        (["--pipeline", "boxes", "--true-boxes", "--preset", "gpu"], 3),
        (["--pipeline", "boxes", "--true-boxes", "--n-step", "1"], 1),
        (["--pipeline", "boxes-offset", "--true-boxes"], 1),  # not measured there
        (["--pipeline", "pixel", "--detector", "det"], 1),
        (["--pipeline", "curl", "--n-step", "2"], 2),
        ([], 1),
    ],
)
def test_boxes_learns_from_three_step_returns_by_default(argv, n_step):
    args = tyro.cli(TrainArgs, args=argv)
    assert build_configs(args)[2].n_step == n_step


def test_randomize_flags_give_the_env_its_ranges():
    args = TrainArgs(TrainFlags(pipeline="curl"), randomize="default", randomize_scale=1.5)
    _, env_config, _ = build_configs(args)
    assert env_config.randomize == randomize.PRESETS["default"].scaled(1.5)
    parts = dataclasses.replace(args, randomize_only=("camera", "floor"))
    assert build_configs(parts)[1].randomize == env_config.randomize.only(["camera", "floor"])
    clean = eval_env_config(EvalArgs(checkpoint=Path("run")), env_config)
    assert clean == dataclasses.replace(env_config, randomize=randomize.RandomizeConfig())
    light = EvalArgs(checkpoint=Path("run"), randomize="train", randomize_only=("light",))
    assert eval_env_config(light, env_config).randomize == env_config.randomize.only(["light"])


def test_eval_under_randomisation_needs_frames(capsys, tiny_run):
    code, _, err = cli(capsys, "eval", "--checkpoint", tiny_run, "--randomize", "default")
    assert_user_error(code, err, "--randomize", "state pipeline")


def test_train_rejects_unknown_pipeline(capsys):
    with pytest.raises(SystemExit) as exc:
        train.main(["--pipeline", "nope"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "nope" in err and "pipeline" in err


def test_a_nested_config_error_names_the_flag(capsys, monkeypatch):
    """CurlConfig refuses the value while tyro builds it: tyro's box (exit 2), in CLI words."""
    monkeypatch.setenv("COLUMNS", "200")  # one line, whatever the terminal
    with pytest.raises(SystemExit) as exc:
        train.main(["--curl.pad", "-1"])
    assert exc.value.code == 2
    assert "--curl.pad (CurlConfig.pad) must be >= 0, got -1" in capsys.readouterr().err


def test_curl_flags_on_a_pipeline_without_curl_are_refused(capsys, tmp_path):
    logdir = tmp_path / "run"
    code, _, err = cli(
        capsys, "--pipeline", "image-aug", "--curl.colour-jitter", "0.2", "--logdir", logdir
    )
    assert_user_error(code, err, "--curl.colour-jitter", "image-aug pipeline does not have")
    assert not logdir.exists()


# --- train: run directories ----------------------------------------------------------------------


def test_help_lists_the_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        train.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "train.py eval --checkpoint RUN" in out and "train.py export --checkpoint RUN" in out
    assert "--eval-episodes" in out


def test_resume_needs_logdir(capsys):
    code, _, err = cli(capsys, "--resume")
    assert_user_error(code, err, "--resume", "--logdir")


def test_resume_from_a_run_without_checkpoints(capsys, tmp_path):
    logdir = tmp_path / "empty"
    logdir.mkdir()
    code, _, err = cli(capsys, "--resume", "--logdir", logdir)
    assert_user_error(code, err, "no checkpoint", str(logdir), "--logdir", "--resume (resume=True)")


def test_resume_and_overwrite_contradict(capsys, tmp_path):
    code, _, err = cli(capsys, "--resume", "--overwrite", "--logdir", tmp_path)
    assert_user_error(code, err, "--overwrite (overwrite=True)", "--resume (resume=True)")


def test_fresh_run_refuses_an_earlier_run_dir(capsys, tmp_path):
    logdir = tmp_path / "run"
    logdir.mkdir()
    (logdir / "metrics.csv").write_text("step\n1\n")

    code, _, err = cli(capsys, *TINY, "--logdir", logdir)

    assert_user_error(code, err, str(logdir), "metrics.csv", "--overwrite", "--resume")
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


@pytest.mark.parametrize(
    ("command", "where", "words"),
    [
        ("eval", lambda tmp: tmp / "reach.txt", ["--video", "reach.txt", ".mp4 or .gif"]),
        ("eval", lambda tmp: tmp / "a_file" / "reach.mp4", ["--video", "cannot be written"]),
        ("eval", lambda tmp: Path("/proc/mjx_reach/reach.gif"), ["--video", "cannot be written"]),
        ("export", lambda tmp: tmp / "a_file" / "policy.npz", ["--out", "cannot be written"]),
        ("export", lambda tmp: Path("/proc/mjx_reach/p.npz"), ["--out", "cannot be written"]),
    ],
)
def test_output_files_are_checked_before_any_work(capsys, tmp_path, command, where, words):
    """Checked first: the checkpoint named does not exist, so a check that came after reading
    it (let alone after the evaluation) would fail on that instead."""
    (tmp_path / "a_file").write_text("not a folder")
    flag = "--video" if command == "eval" else "--out"
    missing = tmp_path / "no_run"
    code, out, err = cli(capsys, command, "--checkpoint", missing, flag, where(tmp_path))
    assert_user_error(code, err, *words)
    assert "does not exist" not in err and not out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]  # nothing made


def test_eval_refuses_to_overwrite_a_video(capsys, tiny_run, tmp_path):
    video = tmp_path / "reach.mp4"
    video.write_bytes(b"keep me")

    code, _, err = cli(capsys, "eval", "--checkpoint", tiny_run, "--video", video)

    assert_user_error(code, err, str(video), "--overwrite")
    assert video.read_bytes() == b"keep me"


def test_eval_unknown_step(capsys, tiny_run):
    code, _, err = cli(capsys, "eval", "--checkpoint", tiny_run, "--step", "7")
    assert_user_error(code, err, "step 7", "[1, 2]", "--step (step=...)")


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
    assert_user_error(code, err, "corrupt", str(state.parent), "--step 1")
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
    epochs = np.isfinite(columns["episode/success_rate"])  # not the greedy evaluation's row
    rates = logs.seed_values(columns, "episode/success_rate")[epochs]
    assert rates.shape == (2, 2)  # 2 epochs x 2 seeds
    mean = columns["episode/success_rate"][epochs]
    np.testing.assert_allclose(mean, rates.mean(axis=1), atol=1e-6)
    assert logs.seed_values(columns, "episodes")[epochs][-1].min() >= 2  # until both had 2
    assert logs.seed_values(columns, "eval/success_rate")[-1].shape == (2,)  # each seed's greedy


def test_the_run_ends_with_a_greedy_evaluation_logged_and_printed(tiny_run_and_output):
    run, out = tiny_run_and_output
    columns = logs.read_metrics(run / "metrics.csv")
    rows = np.isfinite(columns["eval/success_rate"])
    assert rows.sum() == 1 and rows[-1]  # one row, after the last epoch's
    assert columns["step"][-1] == columns["step"][-2]  # at the final env step
    distance = columns["eval/final_distance"][-1]
    done = next(line for line in out.splitlines() if line.startswith("done: "))
    assert "training success (sampled policy, last " in done
    assert f"greedy evaluation on 2 fresh episodes {columns['eval/success_rate'][-1]:.1%}" in done
    assert f"final distance {distance:.3f} m" in done.rpartition("greedy")[2]
    # Its program compiled on another thread while the run trained.
    assert "(its program compiled beside training in " in out


def test_eval_reports_success_and_writes_a_video(capsys, tiny_run, tmp_path):
    video = tmp_path / "reach.mp4"

    code, out, err = cli(
        capsys, "eval", "--checkpoint", tiny_run, "--episodes", "2", "--video", video
    )

    assert code == 0, err
    # Each seed (5 and 6) on the same episodes, then their mean.
    for seed in (5, 6):
        assert f"(epoch 2): seed {seed}: greedy success rate" in out, out
    assert "over 2 episodes" in out and "mean of 2 seeds: greedy success rate" in out
    # The end of the run scored the same episodes (eval's default seed) with the same function.
    distance = logs.read_metrics(tiny_run / "metrics.csv")["eval/final_distance"][-1]
    assert f"mean final distance {distance:.3f} m" in out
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
    once = ["--episodes", "1", "--checkpoint-every", "0", "--eval-episodes", "0"]
    code, _, err = cli(capsys, *TINY, *once, *pixel)
    assert code == 0, err
    saved = json.loads((run / "config.json").read_text())["train"]["detector"]
    assert saved == runs.RUN_DETECTOR and (run / saved / "checkpoints").is_dir()

    shutil.rmtree(original)
    code, out, err = cli(capsys, "eval", "--checkpoint", run, "--episodes", "2")

    assert code == 0, err
    assert "success rate" in out and "over 2 episodes" in out
