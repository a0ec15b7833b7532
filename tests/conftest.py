"""Session-scoped fixtures shared by all test files: one state-only reach env and its jitted steps.

Compiling a batched MJX step is most of this suite's cost (~15-20 s on 2 CPU cores), so test files
use these fixtures instead of jitting their own. The jitted functions count their traces, so any
test can check that it did not make them recompile.
"""

import pytest
from jit_count import CountingJit

from mjx_reach.env import EnvConfig, ReachEnv, VecReachEnv

NUM_ENVS = 4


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
