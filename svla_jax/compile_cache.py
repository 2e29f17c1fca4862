"""JAX's persistent compilation cache for the entry points (train.main, eval.main).

Why: a LIBERO task's evaluation program compiles for about 77 s on an H100 (30 s on the CPU) and a
train step for minutes, every run, although a rerun with another checkpoint of the same config
lowers to the same program (the parameters are arguments, not constants). With the cache on disk
the second run loads the executable instead. MJX-warp's FFI calls are safe to cache: each run
traces its program before the cache is consulted, and that trace registers the calls' static
inputs under the ids the cached executable refers to.

Directory: JAX's own setting where one is made (`JAX_COMPILATION_CACHE_DIR` or
`jax.config.update`), else $SVLA_COMPILE_CACHE (a directory, or `off`), else
~/.cache/svla_jax/xla.
"""
from __future__ import annotations

import os
import pathlib

DEFAULT_DIR = pathlib.Path.home() / ".cache" / "svla_jax" / "xla"


def enable() -> str | None:
    """Turns the cache on (before the first compile) and returns its directory, or None where it is off."""
    import jax

    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return str(configured)
    wanted = os.environ.get("SVLA_COMPILE_CACHE", "")
    if wanted.lower() in ("off", "0", "false", "no"):
        return None
    path = pathlib.Path(wanted).expanduser() if wanted else DEFAULT_DIR
    jax.config.update("jax_compilation_cache_dir", str(path))
    return str(path)
