"""bench/robustness.py (issue 18's robustness table) on two tiny saved curl runs of 2 seeds, one
trained clean and one with the `default` ranges.

Their states are noise at the shapes of the runs' init, saved as train.py saves a run, beside a
written metrics.csv: nothing is trained or compiled to make them. One call of the script over two
conditions (two compiled programs, each shared by both runs, at XLA's lowest optimisation level)
gives the JSON lines and the table that the other tests read; the envs of the conditions are
checked without compiling anything.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import importlib.util
import io
import json
import shutil
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_reach import checkpoint, curl, randomize, runs, sac, training
from mjx_reach.env import EnvConfig
from mjx_reach.randomize import PRESETS, RandomizeConfig

ROOT = Path(__file__).resolve().parents[1]
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def _import_robustness():
    spec = importlib.util.spec_from_file_location("robustness", ROOT / "bench" / "robustness.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["robustness"] = module  # dataclasses look the module up by name
    spec.loader.exec_module(module)
    return module


robustness = _import_robustness()

TRAINER = training.Trainer(
    training.TrainConfig(pipeline="curl", num_envs=2, steps_per_epoch=1, seed=5, seeds=2),
    EnvConfig(image_size=16, episode_length=6),
    sac.SACConfig(
        batch_size=8, actor_hidden=(16,), critic_hidden=(16,), buffer_size=8, min_replay_size=4
    ),
    curl.CurlConfig(num_filters=4, latent_dim=8),
)
TRAINED = {"clean": RandomizeConfig(), "random": PRESETS["default"]}
# Per-seed training success at 500, 1,200 and 2,000 episodes: 95% first counted (a full window
# of 1,000 episodes) at 1,200 and 1,200 for the clean run, 1,200 and 2,000 for the other.
CURVES = {
    "clean": ((0.96, 0.97, 0.99), (0.5, 0.96, 0.98)),
    "random": ((0.96, 0.97, 0.99), (0.2, 0.6, 0.95)),
}
EPISODES = (500, 1200, 2000)
CONDITIONS = ("clean", "image")
EVAL_EPISODES = 3


def _noise_state(trainer: training.Trainer, seed: int) -> training.TrainState:
    """A state of the run's init shapes: floats N(0, 0.3^2), integers 0, zero keys."""
    rng = np.random.default_rng(seed)

    def leaf(s):
        if jnp.issubdtype(s.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(np.zeros((*s.shape, 2), np.uint32))
        if jnp.issubdtype(s.dtype, jnp.floating):
            return jnp.asarray(0.3 * rng.standard_normal(s.shape), s.dtype)
        return jnp.zeros(s.shape, s.dtype)

    return jax.tree.map(
        leaf, jax.eval_shape(trainer.init_seeds, training.seed_keys(trainer.config))
    )


def _write_curve(path: Path, curves) -> None:
    seeds = {
        "episodes": [EPISODES] * 2,
        "episode/success_rate": curves,
    }
    header = ["step", "perf/wall_clock_s"]
    header += [f"{k}{s}" for k in seeds for s in ("", "/seed0", "/seed1")]
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        for i in range(len(EPISODES)):
            row = [100 * (i + 1), 10.0 * (i + 1)]
            for values in seeds.values():
                row += [np.mean([v[i] for v in values]), values[0][i], values[1][i]]
            writer.writerow(row)


@pytest.fixture(scope="module")
def saved_runs(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("robustness")
    paths = {}
    for i, (name, ranges) in enumerate(TRAINED.items()):
        env_config = dataclasses.replace(TRAINER.env_config, randomize=ranges)
        trainer = dataclasses.replace(TRAINER, env_config=env_config)
        paths[name] = base / name
        with checkpoint.CheckpointSaver(checkpoint.checkpoint_dir(paths[name])) as saver:
            saver.save(1, _noise_state(trainer, i), runs.configs_to_json(trainer))
        _write_curve(paths[name] / "metrics.csv", CURVES[name])
    return paths


def _main(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = robustness.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _eval_args(saved_runs: dict[str, Path], out: Path) -> list:
    return [
        saved_runs["clean"], saved_runs["random"], "--out", out, "--conditions", *CONDITIONS,
        "--episodes", EVAL_EPISODES,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def evaluated(saved_runs, tmp_path_factory) -> tuple[Path, str]:
    """The JSON lines file and the stdout of one call over both runs and `CONDITIONS`."""
    out = tmp_path_factory.mktemp("out") / "robustness.jsonl"
    with pytest.MonkeyPatch.context() as patch:
        fast = functools.partial(robustness.compile_program, compiler_options=FAST_COMPILE)
        patch.setattr(robustness, "compile_program", fast)
        code, stdout, err = _main(*_eval_args(saved_runs, out))
    assert code == 0, err
    return out, stdout


def test_every_seed_of_every_run_is_scored_under_every_condition(evaluated):
    out, stdout = evaluated
    records = [json.loads(line) for line in out.read_text().splitlines()]
    evals = [r for r in records if r["record"] == "eval"]
    assert [(r["run"], r["condition"]) for r in evals] == [
        (run, c) for run in ("clean-trained", "default-trained") for c in CONDITIONS
    ]
    assert "compiling 2 programs" in stdout  # a program per condition, shared by the runs
    for r in evals:
        assert r["seeds"] == [5, 6] and r["episodes"] == EVAL_EPISODES
        assert all(0.0 <= x <= 1.0 for x in r["success_rate"])
        distance = np.asarray(r["final_distance"])
        assert np.all(np.isfinite(distance)) and distance[0] != distance[1]  # each seed's agent
        expected = (
            RandomizeConfig() if r["condition"] == "clean" else PRESETS["default"].only(["image"])
        )
        assert RandomizeConfig(**r["ranges"]) == expected
        assert RandomizeConfig(**r["trained"]) == TRAINED[r["path"].rsplit("/", 1)[1]]
    curves = {r["run"]: r["episodes_to_95"] for r in records if r["record"] == "training"}
    assert curves == {"clean-trained": [1200, 1200], "default-trained": [1200, 2000]}


def test_the_table_has_a_row_per_condition_and_the_targets(evaluated):
    _, stdout = evaluated
    table = stdout[stdout.index("Greedy success") :]
    assert "| condition | scale | clean-trained | default-trained |" in table
    rows = [line for line in table.splitlines() if line.startswith("| ")][1:]
    assert [row.split(" | ")[0] for row in rows] == [
        "| clean",
        "| image",
        "| episodes to 95% (training success)",
    ]
    clean, image = rows[0], rows[1]
    assert clean.count(" *") == 2  # the clean scene is inside both runs' training ranges
    assert image.endswith(" * |") and image.count(" *") == 1  # inside the randomised run's only
    assert "1,200 (1,200-1,200; 2/2 seeds) | 1,600 (1,200-2,000; 2/2 seeds)" in rows[2]
    assert (
        "episodes to 95% 1,600 against clean-trained's 1,200: 1.33x; target <= 1.5x: met" in table
    )


def test_the_report_alone_rebuilds_the_same_table(evaluated):
    out, stdout = evaluated
    code, again, err = _main("--report", out)
    assert code == 0, err
    assert again == stdout[stdout.index("Greedy success") :]


def test_a_second_call_skips_what_is_done(evaluated, saved_runs):
    out, _ = evaluated
    before = out.read_text()
    code, stdout, err = _main(*_eval_args(saved_runs, out))  # would compile, were any pair left
    assert code == 0, err
    assert "compiling 0 programs" in stdout and "restored" not in stdout
    assert out.read_text() == before


def test_the_sampled_policy_is_a_column_beside_the_greedy_one(evaluated, saved_runs, tmp_path):
    out = tmp_path / "robustness.jsonl"
    shutil.copy(evaluated[0], out)
    args = ["--out", out, "--conditions", "clean", "--episodes", EVAL_EPISODES]
    with pytest.MonkeyPatch.context() as patch:
        fast = functools.partial(robustness.compile_program, compiler_options=FAST_COMPILE)
        patch.setattr(robustness, "compile_program", fast)
        code, stdout, err = _main(saved_runs["random"], *args, "--policy", "sampled")
    assert code == 0, err
    assert "compiling 1 programs" in stdout  # the greedy records do not count as done
    records = robustness.read_records([out])
    sampled = [r for r in records if r.get("policy") == "sampled"]
    assert [(r["run"], r["condition"]) for r in sampled] == [("default-trained (sampled)", "clean")]
    greedy = next(
        r for r in records if r["run"] == "default-trained" and r.get("condition") == "clean"
    )
    assert sampled[0]["final_distance"] != greedy["final_distance"]  # its actions were drawn
    table = stdout[stdout.index("Greedy success") :]
    assert "| clean-trained | default-trained | default-trained (sampled) |" in table
    assert "default-trained (sampled):" not in table  # the targets are the greedy policy's
    assert "- default-trained: lowest mean success" in table


def test_runs_that_share_a_label_are_the_seeds_of_one_column(evaluated):
    out, _ = evaluated
    records = robustness.read_records([out])
    twin = [
        {
            **r,
            "path": r["path"] + "-twin",
            "success_rate": [0.0] * len(r.get("success_rate", ())),
            "episodes_to_95": [3000] * len(r.get("episodes_to_95", ())),
        }
        for r in records
        if r["run"] == "clean-trained"
    ]
    table = robustness.report(records + twin + twin)  # twin's lines twice: counted once
    clean = next(
        r for r in records if r["run"] == "clean-trained" and r.get("condition") == "clean"
    )
    rates = 100 * np.asarray(clean["success_rate"] + [0.0, 0.0])
    assert f"| clean | 1x | {rates.mean():.1f}% ({rates.min():.1f}-{rates.max():.1f}) *" in table
    assert "2,100 (1,200-3,000; 4/4 seeds)" in table  # both runs' two seeds in one column
    assert "against clean-trained's 2,100" in table


def test_runs_of_one_label_must_be_distinct_and_trained_alike(saved_runs):
    clean, random = (robustness.load_run(f"x={saved_runs[k]}") for k in ("clean", "random"))
    with pytest.raises(ValueError, match="different ranges"):
        robustness.check_labels([clean, random])
    with pytest.raises(ValueError, match="named twice"):
        robustness.check_labels([clean, clean])
    robustness.check_labels([clean, robustness.load_run(f"y={saved_runs['random']}")])
    # Seed 9's one-seed run of the same command evaluates with clean's programs.
    other = dataclasses.replace(clean.trainer.config, seed=9)
    twin = robustness.Run("x", Path("twin"), dataclasses.replace(clean.trainer, config=other))
    condition = robustness.conditions()[1]
    assert twin.under(condition) == clean.under(condition)


def test_each_condition_randomises_its_env_and_only_that(saved_runs):
    run = robustness.load_run(f"mine={saved_runs['random']}")
    assert run.label == "mine" and run.trainer.env_config.randomize == PRESETS["default"]
    every = {c.name: c for c in robustness.conditions()}
    assert len(every) == 17 and list(every)[0] == "clean"
    assert run.under(every["clean"]).make_env().randomizer is None  # trained randomised
    light = run.under(every["light x1.5"]).make_env().randomizer.config
    assert light == PRESETS["default"].only(["light"]).scaled(1.5) and light.light_angle == 37.5
    assert run.under(every["all"]).env_config.randomize == PRESETS["default"]
    env = run.under(every["distractor"]).make_env()
    assert env.randomizer.config == PRESETS["distractor"].only(["distractor"])
    assert env.mj_model.body(randomize.DISTRACTOR).mocapid[0] >= 0  # a model with the distractor
    inside = [n for n, c in every.items() if robustness.within(c.ranges, PRESETS["default"])]
    assert inside == ["clean", "ball", "robot", "floor", "light", "camera", "image", "all"]


def test_wait_stops_when_train_py_exited_without_a_run(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / robustness.EXIT_FILE).write_text("1\n")
    code, _, err = _main(run, "--out", tmp_path / "out.jsonl", "--wait", 5)
    assert code == 2
    assert "train.py exited (status 1) without writing its config.json" in err
