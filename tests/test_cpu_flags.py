"""svla_jax.sim.cpu_flags: the CPU emitter flag is set only where the installed jaxlib's XLA still has it."""
import os
import subprocess
import sys

import pytest

from svla_jax.sim import cpu_flags


def test_flag_by_jaxlib_release():
    assert cpu_flags.fusion_emitters_flag("0.10.2") == cpu_flags.CPU_FLAG
    assert cpu_flags.fusion_emitters_flag("0.9.1") == cpu_flags.CPU_FLAG
    assert cpu_flags.fusion_emitters_flag("0.11.2") is None
    assert cpu_flags.fusion_emitters_flag("0.12.0.dev20270101") is None
    assert cpu_flags.fusion_emitters_flag("1.0.0rc1") is None


def test_apply_adds_once_or_drops_with_a_warning(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    cpu_flags.apply("0.10.2")
    cpu_flags.apply("0.10.2")
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2 " + cpu_flags.CPU_FLAG
    with pytest.warns(UserWarning, match="no longer has"):
        cpu_flags.apply("0.11.2")
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    cpu_flags.apply("0.10.2")  # a value the user chose stays
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"


def test_the_installed_xla_agrees():
    # XLA's own flag parser is the reference: it aborts the process on a flag it does not register
    env = dict(os.environ, XLA_FLAGS=cpu_flags.CPU_FLAG, JAX_PLATFORMS="cpu")
    run = subprocess.run([sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"], env=env,
                         capture_output=True, text=True, timeout=120)
    accepted = run.returncode == 0
    assert accepted == (cpu_flags.fusion_emitters_flag() is not None), run.stderr[-500:]
