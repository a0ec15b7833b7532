"""mjx_reach: a UR3 in MJX learns to reach a ball from camera pixels, all in JAX."""

from mjx_reach import platform as _platform

_platform.configure_xla_for_cpu()
