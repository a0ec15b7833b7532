"""JAX's persistent compilation cache, and where a run's compile time goes.

Compiling the init and the epoch (which records the demos too) is most of a short run
(docs/PERFORMANCE.md). JAX can keep compiled executables on disk, keyed by
the program, its shapes, the XLA flags, the JAX version and the device, so a second run of the
same configuration loads them instead of compiling. `enable_cache` turns that on (train.py does,
by default); `compile_stats` adds up the seconds JAX spends tracing, lowering and compiling (or
loading from the cache), so the host loop can report compile time apart from the rest.
`in_background` compiles a program on another thread while the host loop runs (train.py's
greedy evaluation, during training); its seconds are kept out of `compile_stats`.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import jax
from jax import monitoring

CACHE_ENV = "MJX_REACH_COMPILE_CACHE"
"""Environment variable: a directory for the cache, or 0 / off / false to turn it off."""
_OFF = ("0", "off", "false", "no")
CACHE_MAX_BYTES = 4 << 30  # least recently used entries go past this (JAX's own eviction)
MIN_COMPILE_SECS = 0.5  # programs quicker to compile than this are not worth a disk entry

# JAX's own monitoring events: time spent turning a jitted call into an executable, by stage.
_COMPILE_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "backend_s",  # or reading a cache hit
}
_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_CACHE_WRITE = "/jax/compilation_cache/cache_misses"  # recorded when a new entry is written


def default_cache_dir() -> Path:
    """`$MJX_REACH_COMPILE_CACHE` if it names a directory, else `$XDG_CACHE_HOME/mjx_reach/jax`
    (`~/.cache/mjx_reach/jax`)."""
    named = os.environ.get(CACHE_ENV, "")
    if named and named.lower() not in _OFF:
        return Path(named).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mjx_reach" / "jax"


def enable_cache(directory: Path | None = None) -> Path | None:
    """Turn JAX's persistent compilation cache on in `directory` (default `default_cache_dir()`).

    Returns the directory, or None where `MJX_REACH_COMPILE_CACHE` turns the cache off. Call it
    before the first jitted call: JAX decides whether to use the cache once per process.
    """
    if os.environ.get(CACHE_ENV, "").lower() in _OFF:
        return None
    directory = directory or default_cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECS)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return directory


def programs_dir() -> Path | None:
    """Where the lowered programs go (`program_cache`): `programs/` in the compile cache that
    `enable_cache` turned on; None while it is off."""
    directory = jax.config.jax_compilation_cache_dir
    return Path(directory) / "programs" if directory else None


@dataclasses.dataclass(frozen=True)
class CompileStats:
    """Seconds JAX spent tracing (Python to jaxpr), lowering (jaxpr to StableHLO) and in the
    backend (XLA's compile, or loading the executable from the persistent cache), and the
    cache's hits and writes. Subtract two to get what happened between them. Only the backend's
    share is what the cache saves: tracing and lowering run again in every process."""

    trace_s: float = 0.0
    lower_s: float = 0.0
    backend_s: float = 0.0
    cache_hits: int = 0
    cache_writes: int = 0

    @property
    def seconds(self) -> float:
        """All three stages."""
        return self.trace_s + self.lower_s + self.backend_s

    def __sub__(self, other: CompileStats) -> CompileStats:
        return CompileStats(
            *(getattr(self, f.name) - getattr(other, f.name) for f in dataclasses.fields(self))
        )


_totals: dict[str, float] = {
    "trace_s": 0.0, "lower_s": 0.0, "backend_s": 0.0, "cache_hits": 0, "cache_writes": 0
}  # fmt: skip
_listening = False
# JAX calls the listeners on the thread that compiles: `in_background`'s thread marks itself,
# so its compile is not taken for the host loop's (whose epoch times subtract compile seconds).
_thread = threading.local()


def _counted() -> bool:
    return not getattr(_thread, "background", False)


def _on_duration(event: str, seconds: float, **_: object) -> None:
    if event in _COMPILE_EVENTS and _counted():
        _totals[_COMPILE_EVENTS[event]] += seconds


def _on_event(event: str, **_: object) -> None:
    if not _counted():
        return
    if event == _CACHE_HIT:
        _totals["cache_hits"] += 1
    elif event == _CACHE_WRITE:
        _totals["cache_writes"] += 1


def compile_stats() -> CompileStats:
    """This process's compile totals, counted from the first call (which starts listening to
    JAX's monitoring events)."""
    global _listening
    if not _listening:
        monitoring.register_event_duration_secs_listener(_on_duration)
        monitoring.register_event_listener(_on_event)
        _listening = True
    return CompileStats(**_totals)


def in_background(compile_fn: Callable[[], Any]) -> Future[tuple[Any, float]]:
    """Run `compile_fn` (for example `jit(f).lower(shapes).compile`) on a new thread, and at
    once return a future of its result and the seconds it took.

    XLA compiles without holding the GIL, so the caller's jitted calls go on meanwhile; JAX's
    config contexts (`jax.set_mesh`) are per thread, so `compile_fn` enters those it needs. The
    thread is not a daemon: a process that ends while it compiles (a run stopped or failed
    meanwhile) waits for it, as a daemon thread still inside XLA when Python finalises aborts
    the process ("FATAL: exception not rethrown", status 134).
    """
    compile_stats()  # listening before the thread compiles, so its events are seen as its own
    future: Future[tuple[Any, float]] = Future()

    def work() -> None:
        _thread.background = True
        tick = time.perf_counter()
        try:
            future.set_result((compile_fn(), time.perf_counter() - tick))
        except BaseException as error:  # handed to whoever waits on the future
            future.set_exception(error)

    threading.Thread(target=work, name="background-compile").start()
    return future
