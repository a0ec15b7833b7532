"""The library's side of a run: the measured defaults of `runs.sac_config` and the rules a
`Trainer` enforces however it is built (no compile: these only build configs)."""

from __future__ import annotations

import pytest

from mjx_reach import runs, sac, training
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
