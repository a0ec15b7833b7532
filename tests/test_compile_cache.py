"""JAX's persistent compilation cache through train.py: a second run of the same configuration
loads every program it compiles from the cache and writes none; turned off (the flag, the
environment variable), the cache is never opened.

Each run is its own process (JAX decides once per process whether to use the cache), on the
tiny CLI configuration of test_cli.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_reach import compilation

ROOT = Path(__file__).resolve().parents[1]
# No greedy evaluation at the end: its compile would double each run's time, and the last
# metrics.csv row stays the last epoch's.
TINY = [
    "--num-envs", "2",
    "--seeds", "2",  # the episodes target is then in the epoch program (training.hold_finished)
    "--steps-per-epoch", "20",
    "--batch-size", "8",
    "--eval-episodes", "0",
    "--buffer-size", "1000",  # as test_cli's TINY: the CPU preset's 1e6 is slow at XLA level 0
]  # fmt: skip


def _train(logdir: Path, cache: str, *flags: str) -> dict[str, float]:
    """Run train.py; the last metrics.csv row."""
    env = {**os.environ, "MJX_REACH_COMPILE_CACHE": cache}
    done = subprocess.run(
        [sys.executable, "train.py", *TINY, "--logdir", str(logdir), *flags],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "time: compile" in done.stdout and ", set-up " in done.stdout, done.stdout
    with open(logdir / "metrics.csv") as f:
        return {k: float(v) for k, v in list(csv.DictReader(f))[-1].items() if v}


def test_second_run_loads_every_program_from_the_cache(tmp_path):
    cache = tmp_path / "cache"
    first = _train(tmp_path / "a", str(cache), "--episodes", "2")
    entries = sorted(p.name for p in cache.glob("*-cache"))
    assert any(e.startswith("jit_epoch") for e in entries), entries
    # Another target is the same configuration: the epoch takes it as an argument.
    second = _train(tmp_path / "b", str(cache), "--episodes", "3")
    assert sorted(p.name for p in cache.glob("*-cache")) == entries  # nothing new compiled
    assert second["perf/compile_cache_hits"] >= len(entries) > 0
    assert first["perf/compile_cache_hits"] == 0
    assert second["perf/compile_s"] < first["perf/compile_s"]
    for row in (first, second):  # the split of the run's time counts no second twice
        parts = ("compile", "setup", "demos", "learning")
        assert row["perf/setup_s"] >= 0
        assert sum(row[f"perf/{p}_s"] for p in parts) <= row["perf/wall_clock_s"]
    # The epoch's lowered program was kept by the first run (one for both targets) and read
    # back by the second, which so traced nothing of it (`program_cache`).
    assert len(list((cache / "programs").glob("epoch-*"))) == 1
    assert second["perf/compile_trace_s"] < 0.25 * first["perf/compile_trace_s"]


def test_no_compile_cache_flag(tmp_path):
    """train.py turns the cache on (creating its directory) before it checks the run's flags, so
    a command refused at that check shows the decision without compiling anything: the cache
    directory appears without --no-compile-cache and not with it."""
    refused = ["--devices", "2"]  # the CPU has one device: refused once the cache is decided
    for flags, created in (([], True), (["--no-compile-cache"], False)):
        cache = tmp_path / f"cache{len(flags)}"
        env = {**os.environ, "MJX_REACH_COMPILE_CACHE": str(cache)}
        done = subprocess.run(
            [sys.executable, "train.py", *refused, *flags, "--logdir", str(tmp_path / "run")],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
        )
        assert done.returncode == 2 and "asked for 2 devices" in done.stderr, done.stderr
        assert cache.is_dir() == created, flags
        assert not (tmp_path / "run").exists()


def test_env_turns_the_cache_off(monkeypatch, tmp_path):
    for word in ("off", "0", "False"):
        monkeypatch.setenv(compilation.CACHE_ENV, word)
        assert compilation.enable_cache(tmp_path / "cache") is None
    assert not (tmp_path / "cache").exists()
    monkeypatch.setenv(compilation.CACHE_ENV, str(tmp_path / "named"))
    assert compilation.default_cache_dir() == tmp_path / "named"
    monkeypatch.delenv(compilation.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compilation.default_cache_dir() == tmp_path / "xdg" / "mjx_reach" / "jax"


def test_a_background_compile_is_kept_out_of_the_host_loops_compile_time():
    """train.py compiles the greedy evaluation beside training: its seconds must not be taken
    off the epochs' times (which subtract the compile seconds counted meanwhile)."""
    x = jnp.arange(7.0)
    program = jax.jit(lambda v: jnp.sin(v) * 3.0 - v)
    before = compilation.compile_stats()
    compiled, seconds = compilation.in_background(lambda: program.lower(x).compile()).result()
    assert compilation.compile_stats() - before == compilation.CompileStats()
    assert seconds > 0
    expected = np.sin(np.arange(7.0)) * 3.0 - np.arange(7.0)
    np.testing.assert_allclose(compiled(x), expected, rtol=1e-6)
    jax.jit(lambda v: jnp.cos(v) * 3.0 - v).lower(x).compile()  # the same on this thread
    assert (compilation.compile_stats() - before).seconds > 0


def test_a_failed_background_compile_raises_where_it_is_awaited():
    def fails():
        raise ValueError("bad shapes")

    with pytest.raises(ValueError, match="bad shapes"):
        compilation.in_background(fails).result()
