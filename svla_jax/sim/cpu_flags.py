"""XLA and warp settings for running MJX-warp on the CPU, applied before JAX starts.

`--xla_cpu_use_fusion_emitters=false` (CPU_FLAG) keeps XLA's older CPU emitters for the JAX side of the
MJX graph. It only concerns the CPU backend, so it is harmless where the physics runs on a GPU. XLA
retired those emitters and the flag with them: jaxlib 0.10.2 accepts it, jaxlib 0.11.2 aborts the
process at start-up on it ("Unknown flag in XLA_FLAGS"). So it is added only where the installed jaxlib
still has it (`fusion_emitters_flag`, from the version in jaxlib's package metadata). Warp prints a line per kernel module it loads; `quiet_warp` keeps
evaluation logs readable (SVLA_WARP_VERBOSE=1 brings them back).
"""
from __future__ import annotations

import os
import warnings
from importlib import metadata

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
# the first jaxlib release whose XLA no longer registers CPU_FLAG (0.10.2 has it, 0.11.2 does not)
FLAG_REMOVED_IN = (0, 11)


def _release(version: str) -> tuple[int, ...]:
    parts = []
    for part in version.split(".")[:2]:
        digits = "".join(ch for ch in part if ch.isdigit())
        parts.append(int(digits or 0))
    return tuple(parts)


def installed_jaxlib() -> str | None:
    """The installed jaxlib's version, from its package metadata (no JAX import, so it can run before JAX
    starts); None where jaxlib is not installed."""
    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return None


def fusion_emitters_flag(jaxlib_version: str | None = None) -> str | None:
    """CPU_FLAG where this jaxlib's XLA still registers it, else None. jaxlib_version: the installed one
    (installed_jaxlib) unless given."""
    jaxlib_version = jaxlib_version or installed_jaxlib()
    if jaxlib_version is None:
        return None
    return CPU_FLAG if _release(jaxlib_version) < FLAG_REMOVED_IN else None


def apply(jaxlib_version: str | None = None) -> None:
    """Add CPU_FLAG to XLA_FLAGS where this jaxlib has it, unless set; must run before jax initialises its
    backends. Where this jaxlib lacks the flag, a CPU_FLAG already in XLA_FLAGS (a script or shell from
    jaxlib 0.10) is taken out, with a warning, since XLA would abort on it. jaxlib_version: as in
    fusion_emitters_flag."""
    jaxlib_version = jaxlib_version or installed_jaxlib()
    flag_name = CPU_FLAG.split("=")[0]
    flags = os.environ.get("XLA_FLAGS", "").split()
    if fusion_emitters_flag(jaxlib_version) is None:
        kept = [flag for flag in flags if not flag.startswith(flag_name)]
        if len(kept) != len(flags):
            warnings.warn(f"XLA_FLAGS sets {flag_name}, which this jaxlib ({jaxlib_version}) no longer has "
                          "(XLA would abort on it): dropped", stacklevel=2)
            os.environ["XLA_FLAGS"] = " ".join(kept)
    elif not any(flag.startswith(flag_name) for flag in flags):
        os.environ["XLA_FLAGS"] = " ".join(flags + [CPU_FLAG])


def quiet_warp() -> None:
    if os.environ.get("SVLA_WARP_VERBOSE") == "1":
        return
    try:
        import warp

        warp.config.quiet = True  # the start-up banner
        warp.config.log_level = warp.LOG_WARNING  # a timing line per kernel module loaded
    except ImportError:
        pass
