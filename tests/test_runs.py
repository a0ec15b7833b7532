"""The library's side of a run: the measured defaults of `runs.sac_config` and the rules a
`Trainer` enforces however it is built (no compile: these only build configs)."""

from __future__ import annotations

import dataclasses

import pytest

from mjx_reach import curl, runs, sac, training
from mjx_reach.env import EnvConfig


def test_sparse_reward_defaults_unless_given():
    config = runs.sac_config("state", "sparse")
    assert config.init_alpha == runs.SPARSE_INIT_ALPHA and config.backup_entropy is False
    given = runs.sac_config("state", "sparse", init_alpha=0.3, backup_entropy=True)
    assert given.init_alpha == 0.3 and given.backup_entropy is True
    preset = runs.default_sac_config()
    dense = runs.sac_config("state", "continuous")
    assert (dense.init_alpha, dense.backup_entropy) == (preset.init_alpha, preset.backup_entropy)


def test_paper_preset_keeps_its_table_but_caps_pixel_replay():
    paper = sac.SACConfig.paper()
    assert runs.sac_config("state", "continuous", "paper") == paper
    capped = runs.sac_config("curl", "continuous", "paper")
    assert capped.buffer_size == min(paper.buffer_size, runs.PIXEL_BUFFER_SIZE)


@pytest.mark.parametrize("pipeline", ["state", "pixel", "curl"])
@pytest.mark.parametrize("reward", ["continuous", "sparse"])
def test_gpu_preset_is_what_a_gpu_resolves_on_any_device(monkeypatch, pipeline, reward):
    """`--preset gpu` on a CPU gives the settings `--preset default` gives on a GPU, so a CPU run
    can compute what a GPU run of the same flags does."""
    for separate in (False, True):
        on_cpu = runs.sac_config(pipeline, reward, "gpu", separate)
        monkeypatch.setattr(runs.jax, "default_backend", lambda: "gpu")
        assert on_cpu == runs.sac_config(pipeline, reward, "default", separate)
        monkeypatch.undo()
    assert runs.sac_config(pipeline, reward, "gpu").batch_size == sac.SACConfig().batch_size
    assert runs.sac_config(pipeline, reward).batch_size == runs.default_sac_config().batch_size


@pytest.mark.parametrize(
    "train_config",
    [
        training.TrainConfig(demos=4, demo_mode="prefill"),
        training.TrainConfig(demos=0, demo_mode="separate"),
    ],
)
def test_trainer_built_in_code_refuses_cloning_without_separate_demos(train_config):
    """As the CLI refuses `--bc-weight` without `--demos N --demo-mode separate`: prefill demos
    have no demo rows in the batch, so cloning them would clone nothing."""
    with pytest.raises(ValueError, match="--demo-mode separate"):
        training.Trainer(train_config, EnvConfig(), sac.SACConfig(bc_weight=1.0))
    separate = training.TrainConfig(demos=4, demo_mode="separate")
    trainer = training.Trainer(separate, EnvConfig(), runs.sac_config("state", "continuous"))
    assert trainer.sac_config.bc_weight == 0.0


def test_trainer_refuses_negative_cloning_weight():
    config = training.TrainConfig(demos=4, demo_mode="separate")
    with pytest.raises(ValueError, match="--bc-weight -1"):
        training.Trainer(config, EnvConfig(), sac.SACConfig(bc_weight=-1.0))


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_pipeline_recipes_are_the_defaults_unless_given(monkeypatch, backend):
    """`--pipeline X` alone gets X's measured recipe: more updates per env step on a GPU for the
    pipelines that store no frames (the CPU preset keeps its own), cloning for pixel's separate
    demos, half of every batch from the demos with the sparse reward."""
    monkeypatch.setattr(runs.jax, "default_backend", lambda: backend)
    preset = runs.default_sac_config().updates_per_step
    gpu = backend == "gpu"
    for pipeline in ("state", "boxes", "boxes-offset", "pixel"):
        for reward in ("continuous", "sparse"):
            expected = runs.GPU_UPDATES_PER_STEP[reward] if gpu else preset
            assert runs.sac_config(pipeline, reward).updates_per_step == expected
    for pipeline in ("image-aug", "curl"):
        assert runs.sac_config(pipeline, "continuous").updates_per_step == preset
    # The raw-image network over-fits at the preset's 16 (`Pipeline.gpu_updates_per_step`).
    image = runs.sac_config("image", "continuous", separate_demos=True).updates_per_step
    assert image == (4 if gpu else preset)
    paper = runs.sac_config("image", "continuous", "paper").updates_per_step
    assert paper == sac.SACConfig.paper().updates_per_step
    assert runs.sac_config("state", "continuous", "paper") == sac.SACConfig.paper()
    assert runs.sac_config("state", "continuous", updates_per_step=8).updates_per_step == 8

    for pipeline in ("state", "pixel", "boxes", "boxes-offset"):  # `Pipeline.clone_demos`
        cloned = runs.sac_config(pipeline, "continuous", separate_demos=True)
        assert cloned.bc_weight == runs.DEMO_BC_WEIGHT
        assert cloned.target_entropy == runs.BC_TARGET_ENTROPY
        # Fewer updates with the sparse reward and cloned demos (its critic overestimates at 32).
        sparse = runs.sac_config(pipeline, "sparse", separate_demos=True).updates_per_step
        assert sparse == (runs.GPU_SPARSE_CLONING_UPDATES_PER_STEP if gpu else preset)
        given = runs.sac_config(pipeline, "sparse", separate_demos=True, bc_weight=0.0)
        assert given.updates_per_step == (runs.GPU_UPDATES_PER_STEP["sparse"] if gpu else preset)
    off = runs.sac_config("pixel", "continuous", separate_demos=True, bc_weight=0.0)
    assert off.bc_weight == 0.0 and off.target_entropy is None
    for pipeline, separate in (("pixel", False), ("state", False), ("curl", True), ("image", True)):
        assert runs.sac_config(pipeline, "continuous", separate_demos=separate).bc_weight == 0.0

    assert runs.demo_fraction("sparse") == runs.SPARSE_DEMO_FRACTION
    assert runs.demo_fraction("continuous") == training.TrainConfig().demo_fraction
    assert runs.demo_fraction("sparse", 0.1) == 0.1


def test_a_run_saved_before_the_recipes_and_options_reads_back_as_it_was(tmp_path):
    """Saved runs hold their resolved settings: neither a default that changed since (updates per
    env step, cloning, the demos' share) nor a field added since (`true_boxes`, `shift` of the
    pipelines) changes what an old run's config means."""
    old = {
        "version": runs.CONFIG_VERSION,
        "train": {"pipeline": "state", "num_envs": 64, "demos": 64, "demo_mode": "separate",
                  "demo_fraction": 0.25, "seeds": 1},
        "env": {"reward": "sparse"},
        "sac": {"updates_per_step": 16, "bc_weight": 0.0, "init_alpha": 0.01},
    }  # fmt: skip
    trainer = runs.trainer_from_json(old, tmp_path)
    assert trainer.config.true_boxes is False and trainer.config.demo_fraction == 0.25
    assert trainer.pipeline.shift == 0 and trainer.make_env().config.reward == "sparse"
    assert trainer.sac_config.updates_per_step == 16 and trainer.sac_config.bc_weight == 0.0
    assert trainer.sac_config == dataclasses.replace(
        sac.SACConfig(), updates_per_step=16, init_alpha=0.01
    )
    again = runs.trainer_from_json(runs.configs_to_json(trainer), tmp_path)
    assert again == trainer
    # A curl run saved before the joint step and bf16 encoders became the default took CURL's
    # two steps in float32; one saved since keeps what it names.
    old["train"] = {"pipeline": "curl", "num_envs": 64, "seeds": 1}
    old["curl"] = {"num_filters": 32}
    before = runs.trainer_from_json(old, tmp_path).curl_config
    assert (before.update, before.compute_dtype) == ("separate", "float32")
    old["curl"] = dataclasses.asdict(curl.CurlConfig())
    saved = runs.trainer_from_json(old, tmp_path).curl_config
    assert saved == curl.CurlConfig() and (saved.update, saved.compute_dtype) == (
        "joint",
        "bfloat16",
    )
