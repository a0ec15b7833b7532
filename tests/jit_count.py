"""`CountingJit`: a `jax.jit` that counts its traces, shared by the tests that check a jitted
function is traced once across calls."""

from collections.abc import Callable
from typing import Any

import jax


class CountingJit:
    """`jax.jit(fn, **jit_kwargs)` counting its traces: the Python body runs only on a trace."""

    def __init__(self, fn: Callable, **jit_kwargs: Any):
        self.traces = 0

        def counted(*args):
            self.traces += 1
            return fn(*args)

        self._jitted = jax.jit(counted, **jit_kwargs)

    def __call__(self, *args):
        return self._jitted(*args)

    def executables(self) -> int:
        """How many programs jit holds for it: one more means a call compiled again (a new
        input layout or committed-ness can do that without a new trace)."""
        return self._jitted._cache_size()
