"""Session-scoped fixtures shared by all test files: one state-only reach env and its jitted steps.

Compiling a batched MJX step is most of this suite's cost (~15-20 s on 2 CPU cores), so test files
use these fixtures instead of jitting their own. The jitted functions count their traces, so any
test can check that it did not make them recompile.
"""

import jax
import pytest

from mjx_reach.env import EnvConfig, ReachEnv, VecReachEnv

NUM_ENVS = 4


class Traced:
    """`jax.jit(fn)` counting its traces: the Python body runs only when JAX traces it."""

    def __init__(self, fn):
        self.traces = 0

        def counted(*args):
            self.traces += 1
            return fn(*args)

        self._jitted = jax.jit(counted)

    def __call__(self, *args):
        return self._jitted(*args)


@pytest.fixture(scope="session")
def env() -> ReachEnv:
    """The default reach env without rendering."""
    return ReachEnv(EnvConfig())


@pytest.fixture(scope="session")
def vec_env(env: ReachEnv) -> VecReachEnv:
    return VecReachEnv(env, NUM_ENVS)


@pytest.fixture(scope="session")
def vec_reset(vec_env: VecReachEnv) -> Traced:
    """Jitted `vec_env.reset(key) -> State` with a leading axis of `NUM_ENVS`."""
    return Traced(vec_env.reset)


@pytest.fixture(scope="session")
def vec_step(vec_env: VecReachEnv) -> Traced:
    """Jitted `vec_env.step(state, action (NUM_ENVS, 6))`, with next-step auto-reset."""
    return Traced(vec_env.step)
