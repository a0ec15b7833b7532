"""Data-parallel training over the `envs` mesh axis: same learning on 2 devices as on 1, a split env
axis and update batch, checkpoints that move between device counts, and clear errors for uneven
splits.

JAX fixes the CPU device count when it starts, so the 2-device side runs once, in a subprocess
with `--xla_force_host_platform_device_count=2`, and reports back as JSON; the tests below read
that report. The 1-device side is `tests/test_training.py`'s tiny `PLAIN` run, compiled here as
there (the suite's compile cache holds its programs), which the subprocess's run is compared
with; each side restores the other's checkpoint and trains on. The subprocess compiles the
2-device epoch (about 25 s on 2 CPU cores, most of this file's cost).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P
from test_training import PLAIN, _compile, _leaves, _restore

from mjx_reach import checkpoint, sac, sharding, training
from mjx_reach.env import EnvConfig

ROOT = Path(__file__).resolve().parents[1]  # where train.py lives
RTOL, ATOL = 1e-4, 1e-5
EPOCHS = 3
NUM_ENVS = PLAIN.config.num_envs

SCRIPT = textwrap.dedent(
    r"""
    import json, re, sys
    from pathlib import Path

    # First of all, before anything here can start a backend: importing train.py starts none
    # (test_importing_train_starts_no_backend reads this; one interpreter start fewer).
    sys.path.insert(0, {root!r})
    import train
    from jax._src import xla_bridge

    backends_after_import = sorted(xla_bridge._backends)

    import jax
    import numpy as np

    sys.path.insert(0, {tests!r})
    from test_training import PLAIN as trainer

    from mjx_reach import checkpoint, evaluation, sharding, training
    from mjx_reach.env import EnvConfig, ReachEnv
    from mjx_reach.vec_env import VecReachEnv

    EPOCHS = {epochs}
    ONE_CHECKPOINT, ONE_LEAVES, OUT = map(Path, sys.argv[1:])
    FAST_COMPILE = {{"xla_backend_optimization_level": 0}}
    NUM_ENVS = trainer.config.num_envs
    key = jax.random.key(0)
    abstract = jax.eval_shape(trainer.init, key)
    report = {{"backends_after_import": backends_after_import}}
    report["device_count"] = jax.device_count()
    compiles = []  # XLA compilations of anything, as jax.monitoring reports them
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, _, **kw: compiles.append(event)
        if event == "/jax/core/compile/backend_compile_duration"
        else None
    )

    def leaves(tree):
        out = {{}}
        for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
            if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
                x = jax.random.key_data(x)
            out[jax.tree_util.keystr(path)] = np.asarray(x)
        return out

    def layout(state):
        qpos, action = state.env.data.qpos, state.buffer.data["action"]
        return {{
            "qpos_devices": qpos.sharding.num_devices,
            "qpos_shards": sorted({{tuple(s.data.shape) for s in qpos.addressable_shards}}),
            "rng_devices": state.env.info["rng"].sharding.num_devices,
            "action_shards": sorted({{tuple(s.data.shape) for s in action.addressable_shards}}),
            "agent_replicated": all(
                x.sharding.is_fully_replicated for x in jax.tree.leaves(state.agent)
            ),
            "key_replicated": state.key.sharding.is_fully_replicated,
        }}

    # Every gradient step's batch split over the 2 devices, the envs too.
    mesh = sharding.make_mesh(2)
    layout_2 = sharding.train_state_shardings(abstract, mesh, NUM_ENVS)
    init = jax.jit(trainer.init, out_shardings=layout_2, compiler_options=FAST_COMPILE)
    epoch = jax.jit(
        trainer.make_epoch(sharding.batch_sharding(mesh)),
        in_shardings=(layout_2,),
        out_shardings=(layout_2, sharding.replicated(mesh)),
        donate_argnums=0,
        compiler_options=FAST_COMPILE,
    )
    state = init(key)
    for _ in range(EPOCHS):
        state, metrics = epoch(state)
    report["layout_2"] = layout(state)
    report["updates_2"] = int(state.agent.step)
    report["metrics_replicated_2"] = all(
        m.sharding.is_fully_replicated for m in metrics.values()
    )
    # For the 1-device side to compare with and to restore.
    np.savez(OUT / "two.npz", **leaves(state))
    with checkpoint.CheckpointSaver(OUT / "two_checkpoint") as saver:
        saver.save(EPOCHS, state, {{"saved_on": 2}})

    # Collectives of the compiled 2-device epoch: (op, result shapes) of each.
    hlo = epoch.lower(state).compile().as_text()
    op = r"= (.+?) (all-gather|all-to-all|collective-permute|all-reduce)(?:-start)?\("
    report["collectives"] = [[m.group(2), m.group(1)] for m in re.finditer(op, hlo)]
    # The critic's first layer (32 wide) on this device's rows: B/2 = 8 when split, else 16.
    report["critic_dot_rows"] = sorted(
        {{int(m.group(1)) for m in re.finditer(r"f32\[(\d+),32\]\S* dot\(", hlo)}}
    )
    report["buffer_steps"] = int(state.buffer.max_steps)

    # The 1-device run's checkpoint restored into this layout; training goes on with the
    # compiled epoch, no recompile.
    goal = sharding.with_shardings(checkpoint.abstract_state(abstract), layout_2)
    restored, config, _ = checkpoint.restore(ONE_CHECKPOINT, goal)
    saved, got = np.load(ONE_LEAVES), leaves(restored)
    report["restore_1_to_2"] = {{
        "config": config,
        "not_equal": [
            k for k, a in got.items()
            if a.dtype != saved[k].dtype or a.tobytes() != saved[k].tobytes()
        ],
        "layout": layout(restored),
    }}
    before = len(compiles)
    restored, metrics = epoch(restored)
    report["restore_1_to_2"]["compiles"] = len(compiles) - before
    report["restore_1_to_2"]["finite"] = all(
        bool(np.isfinite(m)) for m in jax.device_get(metrics).values()
    )

    # Rendering runs per device on its own envs under the mesh (`sharding.per_env_shard`), the same
    # frames as on one device.
    vec = VecReachEnv(ReachEnv(EnvConfig(render=True, image_size=16)), NUM_ENVS)
    plain = jax.jit(vec.reset)(key).obs["pixels"]
    jaxpr = str(jax.make_jaxpr(vec.reset)(key))
    report["render_shard_maps_without_mesh"] = jaxpr.count("shard_map")
    with jax.set_mesh(mesh):
        report["render_shard_maps"] = str(jax.make_jaxpr(vec.reset)(key)).count("shard_map")
        split = jax.jit(vec.reset)(key).obs["pixels"]
    report["render_equal"] = bool(np.array_equal(np.asarray(plain), np.asarray(split)))
    report["render_devices"] = split.sharding.num_devices

    # The greedy evaluation at the end of a run, under the mesh: 3 episodes on 2 devices run as
    # one batch of 4 envs, so the renderer's shards stay even.
    image = training.Trainer(
        training.TrainConfig(num_envs=NUM_ENVS, steps_per_epoch=10, pipeline="image"),
        EnvConfig(render=True, image_size=16, episode_length=5),
        trainer.sac_config,
    )
    agents = jax.eval_shape(image.init_seeds, training.seed_keys(image.config)).agent
    with jax.set_mesh(mesh):
        report["eval_envs_3"] = evaluation.eval_envs(3)
        out = jax.eval_shape(lambda a: evaluation.evaluate_agents(image, a, 3, key), agents)
    report["eval_traced"] = sorted(out)

    uneven = training.Trainer(
        training.TrainConfig(num_envs=3, steps_per_epoch=10),
        trainer.env_config,
        trainer.sac_config,
    )
    try:
        sharding.train_state_shardings(jax.eval_shape(uneven.init, key), mesh, 3)
        report["uneven_error"] = None
    except ValueError as e:
        report["uneven_error"] = str(e)
    report["total_compiles"] = len(compiles)
    print("REPORT " + json.dumps(report))
    """
)


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    """`PLAIN`'s run of `EPOCHS` epochs on one device, compiled as tests/test_training.py does;
    its jitted functions, its final state and a folder holding its checkpoint and leaves."""
    compiled = _compile(PLAIN)
    state, _ = compiled.run(compiled.init(jax.random.key(0)), epochs=EPOCHS)
    folder = tmp_path_factory.mktemp("one_device")
    with checkpoint.CheckpointSaver(folder / "checkpoint") as saver:
        saver.save(EPOCHS, state, {"saved_on": 1})
    np.savez(folder / "leaves.npz", **_leaves(state))
    return compiled, state, folder


@pytest.fixture(scope="module")
def two_device_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("two_devices")


@pytest.fixture(scope="module")
def report(one_device, two_device_dir) -> dict:
    """Run the 2-device side in a fresh interpreter and parse its JSON report."""
    code = SCRIPT.format(root=str(ROOT), tests=str(ROOT / "tests"), epochs=EPOCHS)
    folder = one_device[2]
    # The suite's XLA flags (conftest: optimisation level 0) and 2 CPU devices.
    flags = "--xla_force_host_platform_device_count=2 --xla_cpu_use_fusion_emitters=false"
    env = {**os.environ, "XLA_FLAGS": f"{os.environ['XLA_FLAGS']} {flags}", "JAX_PLATFORMS": "cpu"}
    argv = [folder / "checkpoint", folder / "leaves.npz", two_device_dir]
    result = subprocess.run(
        [sys.executable, "-c", code, *map(str, argv)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, f"subprocess failed:\n{result.stderr[-4000:]}"
    lines = [line for line in result.stdout.splitlines() if line.startswith("REPORT ")]
    assert lines, f"no report in the output:\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
    return json.loads(lines[-1].removeprefix("REPORT "))


def _not_equal(saved: dict[str, np.ndarray], got: dict[str, np.ndarray]) -> list[str]:
    """The leaves of `saved` whose dtype or bytes differ in `got`."""
    same = lambda a, b: a.dtype == b.dtype and a.tobytes() == b.tobytes()  # noqa: E731
    return [k for k, a in saved.items() if not same(got[k], a)]


def test_two_devices_learn_the_same_params_as_one(one_device, report, two_device_dir):
    assert report["device_count"] == 2
    _, one, _ = one_device
    # 40 transitions are sampleable after the first epoch: SAC updated in the later ones.
    assert int(one.agent.step) > 0 and report["updates_2"] == int(one.agent.step)
    two, mine = dict(np.load(two_device_dir / "two.npz")), _leaves(one)
    assert set(two) == set(mine)
    for part in (".agent", ".buffer"):
        names = [name for name in mine if name.startswith(part)]
        far = [n for n in names if not np.allclose(two[n], mine[n], rtol=RTOL, atol=ATOL)]
        assert names and not far, far


def test_replay_buffer_is_never_gathered(report):
    # Sampling gathers each device's own rows and all-reduces the (G, B) batch; an all-gather of
    # a (T, ...) buffer leaf would copy the whole replay memory to every device at every update.
    # Only the bool validity mask (T, E) may be gathered (for the flat inverse-CDF sampling).
    steps = report["buffer_steps"]
    assert any(f"pred[{steps}," in shapes for _, shapes in report["collectives"]), "parser broken"
    big = [
        (op, shapes)
        for op, shapes in report["collectives"]
        if re.search(rf"\b(?!pred)\w+\[{steps},", shapes)
    ]
    assert not big, big


def test_update_is_split_over_devices_and_gradients_all_reduced(report):
    # Each device runs the 32-wide layers on its 8 of the 16 batch rows, never on all 16 ...
    rows = report["critic_dot_rows"]
    assert 8 in rows and 16 not in rows, rows
    # ... and the compiler sums the twin critic's gradients (leaves (2, 32, 32)) over devices.
    reduced = [shapes for op, shapes in report["collectives"] if op == "all-reduce"]
    assert any("f32[2,32,32]" in shapes for shapes in reduced), reduced


def test_evaluation_batch_is_even_over_devices(report):
    # An odd --eval-episodes on 2 devices traces (the renderer's shard_map needs even shards).
    assert report["eval_envs_3"] == 4
    assert report["eval_traced"] == ["eval/final_distance", "eval/success_rate"]


def test_env_axis_is_split_and_learner_replicated(one_device, report):
    qpos = one_device[1].env.data.qpos
    assert qpos.sharding.num_devices == 1 and qpos.shape[0] == NUM_ENVS
    two = report["layout_2"]
    assert two["qpos_devices"] == 2 and two["rng_devices"] == 2
    # Each device holds half of the envs: (2, nq) env rows, (T, 2, 6) buffer columns.
    assert [shape[0] for shape in two["qpos_shards"]] == [2]
    assert [shape[1:] for shape in two["action_shards"]] == [[2, 6]]
    assert two["agent_replicated"] and two["key_replicated"]
    assert report["metrics_replicated_2"]


def test_one_device_checkpoint_trains_on_two(report):
    restored = report["restore_1_to_2"]
    assert restored["config"] == {"saved_on": 1}
    assert restored["not_equal"] == [], "restored leaves differ from the saved state"
    assert restored["layout"]["qpos_devices"] == 2
    assert restored["layout"]["agent_replicated"]
    assert restored["finite"]
    assert report["total_compiles"] > 0, "the compile counter counts nothing"
    assert restored["compiles"] == 0, "the restored layout made the epoch compile again"


def test_two_device_checkpoint_trains_on_one(one_device, report, two_device_dir):
    compiled = one_device[0]
    restored, config, step = _restore(two_device_dir / "two_checkpoint", PLAIN)
    assert (step, config) == (EPOCHS, {"saved_on": 2})
    saved = dict(np.load(two_device_dir / "two.npz"))
    assert _not_equal(saved, _leaves(restored)) == [], "restored leaves differ from the saved"
    assert all(x.sharding.num_devices == 1 for x in jax.tree.leaves(restored))
    # Training goes on with the compiled epoch: no new trace, no new executable.
    traces, executables = compiled.epoch.traces, compiled.epoch.executables()
    assert executables > 0, "the executable counter counts nothing"
    _, metrics = compiled.epoch(restored)
    assert (compiled.epoch.traces, compiled.epoch.executables()) == (traces, executables)
    assert all(np.isfinite(v) for v in jax.device_get(metrics).values())


def test_rendering_is_split_per_device_under_the_mesh(report):
    assert report["render_shard_maps_without_mesh"] == 0
    assert report["render_shard_maps"] == 1
    assert report["render_devices"] == 2
    assert report["render_equal"]


def test_uneven_split_names_both_numbers(report):
    message = report["uneven_error"]
    assert message is not None
    assert "--num-envs 3 (TrainConfig.num_envs)" in message and "2 devices" in message
    assert "--num-envs 4" in message


def test_check_divisible_and_mesh_size_errors():
    sharding.check_divisible(8, 4)
    with pytest.raises(
        ValueError, match=r"--num-envs 6 \(TrainConfig.num_envs\) is not divisible by the 4 devices"
    ):
        sharding.check_divisible(6, 4)
    sharding.check_batch_divisible(512, 4)
    with pytest.raises(
        ValueError, match=r"--batch-size 6 \(SACConfig.batch_size\) .* 4 devices.*--batch-size 8"
    ):
        sharding.check_batch_divisible(6, 4)
    with pytest.raises(ValueError, match="--devices between 1 and"):
        sharding.make_mesh(jax.device_count() + 1)
    with pytest.raises(ValueError, match="--devices between 1 and"):
        sharding.make_mesh(0)
    assert sharding.make_mesh(1).shape == {sharding.ENV_AXIS: 1}


def test_layout_of_every_part_demo_buffer_included():
    small = sac.SACConfig(
        batch_size=16, actor_hidden=(32, 32), critic_hidden=(32, 32), buffer_size=2000
    )
    config = training.TrainConfig(num_envs=4, demos=4, demo_mode="separate")
    trainer = training.Trainer(config, EnvConfig(episode_length=30), small)
    shapes = jax.eval_shape(trainer.init, jax.random.key(0))
    layout = sharding.train_state_shardings(shapes, sharding.make_mesh(1), 4)

    def specs(tree):
        return {s.spec for s in jax.tree.leaves(tree)}

    assert specs(layout.env) == {P(sharding.ENV_AXIS)}
    for buffer in (layout.buffer, layout.demo_buffer):
        assert specs(buffer.data) == {P(None, sharding.ENV_AXIS)}
        assert specs((buffer.ptr, buffer.size)) == {P()}
    parts = (layout.agent, layout.stats, layout.key, layout.env_steps, layout.demo_phase)
    assert specs(parts) == {P()}
    # A num_envs that is not the state's: the first env leaf is named.
    with pytest.raises(ValueError, match=r"env\..* should be the 2 envs"):
        sharding.train_state_shardings(shapes, sharding.make_mesh(1), 2)


def test_layout_with_a_seed_axis_keeps_the_seeds_whole():
    small = sac.SACConfig(
        batch_size=16, actor_hidden=(32, 32), critic_hidden=(32, 32), buffer_size=2000
    )
    config = training.TrainConfig(num_envs=4, seeds=3)
    trainer = training.Trainer(config, EnvConfig(episode_length=30), small)
    shapes = jax.eval_shape(trainer.init_seeds, training.seed_keys(config))
    layout = sharding.train_state_shardings(shapes, sharding.make_mesh(1), 4, seed_axis=True)

    specs = {s.spec for s in jax.tree.leaves(layout.env)}
    assert specs == {P(None, sharding.ENV_AXIS)}
    assert {s.spec for s in jax.tree.leaves(layout.buffer.data)} == {
        P(None, None, sharding.ENV_AXIS)
    }
    assert {s.spec for s in jax.tree.leaves(layout.agent)} == {P()}
    # Without the flag the seed axis (3) is taken for the envs (4), and the error says so.
    with pytest.raises(ValueError, match=r"env\..* should be the 4 envs"):
        sharding.train_state_shardings(shapes, sharding.make_mesh(1), 4)


def test_importing_train_starts_no_backend(report):
    # `--distributed` calls jax.distributed.initialize() first thing in train(), which JAX
    # refuses once a backend exists: importing the CLI and the package must not create one.
    # Checked first thing in the 2-device subprocess, a fresh interpreter.
    assert report["backends_after_import"] == []
    assert report["device_count"] == 2  # the check ran where backends are made
