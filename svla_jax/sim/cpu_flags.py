"""XLA and warp settings for running MJX-warp on the CPU, applied before JAX starts.

XLA's CPU fusion emitters make the MJX physics graph 50-5000x slower to compile and run on the CPU;
`--xla_cpu_use_fusion_emitters=false` turns them off (the flag only concerns the CPU backend, so it is
harmless where the physics runs on a GPU). Warp prints a line per kernel module it loads; `quiet` keeps
evaluation logs readable (SVLA_WARP_VERBOSE=1 brings them back).
"""
from __future__ import annotations

import os

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def apply() -> None:
    """Add CPU_FLAG to XLA_FLAGS unless set; must run before jax initialises its backends."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + CPU_FLAG).strip()


def quiet_warp() -> None:
    if os.environ.get("SVLA_WARP_VERBOSE") == "1":
        return
    try:
        import warp

        warp.config.quiet = True  # the start-up banner
        warp.config.log_level = warp.LOG_WARNING  # a timing line per kernel module loaded
    except ImportError:
        pass
