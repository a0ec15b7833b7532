"""XLA settings this project needs before JAX starts.

On CPU, XLA's fusion emitters make vmapped MJX physics 20-30x slower (see the platform notes), so
`--xla_cpu_use_fusion_emitters=false` is set when the user has not chosen it. XLA aborts the
process on a flag it does not know, and the GPU build of jaxlib 0.11.2 does not know this one, so
it is only set for a CPU-only jaxlib of a version known to accept it (0.10).
"""

import importlib.metadata
import importlib.util
import os

CPU_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false"
_FLAG_KNOWN_IN = ("0.10.",)  # jaxlib versions checked to accept the flag
_GPU_PLUGINS = ("jax_cuda12_plugin", "jax_cuda13_plugin", "jax_rocm60_plugin", "jax_rocm7_plugin")


def _gpu_plugin_installed() -> bool:
    return any(importlib.util.find_spec(name) is not None for name in _GPU_PLUGINS)


def configure_xla_for_cpu() -> None:
    """Set the CPU fusion flag unless XLA_FLAGS mentions it, a GPU plugin is installed, or the
    installed jaxlib is not known to accept it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags or _gpu_plugin_installed():
        return
    try:
        version = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return
    if version.startswith(_FLAG_KNOWN_IN):
        os.environ["XLA_FLAGS"] = f"{flags} {CPU_XLA_FLAGS}".strip()
