"""Test-session environment: 8 fake CPU devices, fast MJX on CPU, persistent compile cache, no hub."""
import os
import pathlib

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
_flags = os.environ.get("XLA_FLAGS", "")
_wanted = ["--xla_force_host_platform_device_count=8"]
_OPTIMIZE = os.environ.get("SVLA_XLA_OPTIMIZE", "0") == "1"
if not _OPTIMIZE:
    # Tiny models: compile time dominates, so skip XLA's expensive CPU optimisations (~4x faster
    # compiles). Physics tests, whose run time matters, run with SVLA_XLA_OPTIMIZE=1 (see Makefile).
    _wanted += ["--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true"]
for flag in _wanted:
    if flag.split("=")[0] not in _flags:
        _flags += " " + flag
os.environ["XLA_FLAGS"] = _flags.strip()

from svla_jax.sim import cpu_flags  # noqa: E402  (imports jax but starts no backend)

cpu_flags.apply()  # MJX on the CPU: XLA's older CPU emitters, where this jaxlib still has them

import jax  # noqa: E402  (after XLA_FLAGS)

_CACHE = pathlib.Path(__file__).resolve().parent.parent / ".jax_cache"
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
# Fast-compile processes store every compile, also the sub-second ones (op-by-op inits, small jits): processes
# that tests start with the same flags (SIGKILL and resume, the sim eval's training run) load them instead of
# compiling again. The physics process keeps a 1 s floor: its many small compiles (~0.5 MB each) cost more
# to store than that would save.
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0 if _OPTIMIZE else 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_collection_modifyitems(config, items):
    """Each test file is one pytest-xdist group (`make test` runs `--dist loadgroup`), so a file's module
    fixtures are built once, as under loadfile; a file that marks itself with a shared `xdist_group` runs
    in one worker with the other files of that group, never beside them."""
    for item in items:
        if not any(item.iter_markers("xdist_group")):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
