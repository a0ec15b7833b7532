"""Session-scoped fixtures shared by all test files: one state-only reach env and its jitted steps.

Compiling a batched MJX step is most of this suite's cost (~15-20 s on 2 CPU cores), so test files
use these fixtures instead of jitting their own. The jitted functions count their traces, so any
test can check that it did not make them recompile.
"""

import os
import shutil
import subprocess
import sys
import tempfile

os.environ.setdefault("MUJOCO_GL", "osmesa")  # headless MuJoCo renderer; read when mujoco loads
# One compile cache for the whole run, not the user's: the controller makes it, and the xdist
# workers and the train.py processes they start inherit it, so a program compiled by one test is
# loaded by every other that builds the same one (test_cli's tiny run is test_faults' and a
# table1 cell's). Removed when the run ends; test_compile_cache's runs name their own.
_SUITE_CACHE = "MJX_REACH_SUITE_COMPILE_CACHE"
if _SUITE_CACHE not in os.environ:
    os.environ[_SUITE_CACHE] = tempfile.mkdtemp(prefix="mjx_reach_suite_cache_")
os.environ["MJX_REACH_COMPILE_CACHE"] = os.environ[_SUITE_CACHE]
# XLA's lowest backend optimisation level for every compile, in the test process and the
# train.py subprocesses that inherit it: it about halves a CPU compile, most of the suite's cost.
# Tests that compare two programs' outputs bit for bit pin their programs' level (test_randomize).
os.environ["XLA_FLAGS"] = (
    f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()
)

import pytest  # noqa: E402
from jit_count import CountingJit  # noqa: E402

from mjx_reach import compilation  # noqa: E402
from mjx_reach.env import EnvConfig, ReachEnv  # noqa: E402
from mjx_reach.vec_env import VecReachEnv  # noqa: E402

# Before the first compile: JAX decides once per process whether it uses the cache.
compilation.enable_cache()  # MJX_REACH_COMPILE_CACHE, set above

NUM_ENVS = 4

# The slowest files first, in the order of their summed test time in a whole-suite run on 2 CPU
# cores (2026-12-16): each xdist worker takes the next file when it is done with one (pyproject's
# --dist loadfile --no-loadscope-reorder keeps this order), so no long file is left to run alone
# at the end while the other worker idles. The other files follow in collection order.
SLOW_FILES_FIRST = (
    "test_training.py",
    "test_cli.py",
    "test_detector_obs.py",
    "test_curl.py",
    "test_table1.py",
    "test_faults.py",
    "test_compile_cache.py",
    "test_expert.py",
    "test_robustness.py",
    "test_sharding.py",
    "test_env.py",
    "test_render_pallas.py",
    "test_detector.py",
)

# Opens a 1x1 context the way `mujoco.Renderer` does; run apart, so a failure cannot leave a
# half-loaded GL library in the test process. It prints only the error (os._exit skips the
# context's __del__, which adds a second, misleading one).
_GL_PROBE = """
import os, mujoco
try:
    c = mujoco.GLContext(1, 1)
    c.make_current()
    c.free()
except Exception as e:
    print(f"{type(e).__name__}: {e}", flush=True)
    os._exit(1)
"""


def pytest_configure(config: pytest.Config) -> None:
    """Stop at start, in one line, when MuJoCo's renderer cannot get GL (unless the tests that
    need it are deselected with -m 'not mujoco_gl'). Under pytest-xdist only the controller
    probes, before any worker starts."""
    if hasattr(config, "workerinput") or "not mujoco_gl" in (config.option.markexpr or ""):
        return
    gl = os.environ["MUJOCO_GL"]
    probe = subprocess.run([sys.executable, "-c", _GL_PROBE], capture_output=True, text=True)
    if probe.returncode != 0:
        error = (probe.stdout.strip() or probe.stderr.strip() or "no error text").splitlines()[-1]
        error = error.split(". ")[0]  # the first sentence names the missing library
        pytest.exit(
            f"MuJoCo's OpenGL renderer cannot start with MUJOCO_GL={gl} ({error[:160]}): "
            "install OSMesa (apt-get install libosmesa6), or set MUJOCO_GL=egl where a GPU "
            "driver is present; or deselect these tests with -m 'not mujoco_gl'",
            returncode=pytest.ExitCode.USAGE_ERROR,
        )


def pytest_unconfigure(config: pytest.Config) -> None:
    if not hasattr(config, "workerinput"):  # the controller, once every worker is done
        shutil.rmtree(os.environ[_SUITE_CACHE], ignore_errors=True)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Run `SLOW_FILES_FIRST` first (a stable sort: each file's tests keep their order)."""
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(scope="session")
def env() -> ReachEnv:
    """The default reach env without rendering."""
    return ReachEnv(EnvConfig())


@pytest.fixture(scope="session")
def vec_env(env: ReachEnv) -> VecReachEnv:
    return VecReachEnv(env, NUM_ENVS)


@pytest.fixture(scope="session")
def vec_reset(vec_env: VecReachEnv) -> CountingJit:
    """Jitted `vec_env.reset(key) -> State` with a leading axis of `NUM_ENVS`."""
    return CountingJit(vec_env.reset)


@pytest.fixture(scope="session")
def vec_step(vec_env: VecReachEnv) -> CountingJit:
    """Jitted `vec_env.step(state, action (NUM_ENVS, 6))`, with next-step auto-reset."""
    return CountingJit(vec_env.step)
