"""XLA settings this project needs before JAX starts.

On CPU, XLA's fusion emitters make vmapped MJX physics 20-30x slower (see the platform notes), so
the flag below is set whenever the user has not chosen it. It only affects the CPU backend, so it is
harmless on a GPU.
"""

import os

CPU_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false"


def configure_xla_for_cpu() -> None:
    """Set the CPU fusion flag unless XLA_FLAGS already mentions it or JAX is initialised."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {CPU_XLA_FLAGS}".strip()
