"""The lighter CPU code generation: where it applies, that a user's level is kept, and that it acts."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from memonav_jax import compilation


@pytest.fixture
def env(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    return monkeypatch


def test_cpu_platform_gets_the_lighter_codegen_added_to_the_users_flags(env):
    env.setenv("JAX_PLATFORMS", "cpu")
    env.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
    assert compilation.lighter_cpu_codegen()
    assert os.environ["XLA_FLAGS"] == ("--xla_force_host_platform_device_count=4 "
                                       f"--xla_backend_optimization_level={compilation.CPU_LLVM_LEVEL} "
                                       "--xla_cpu_use_fusion_emitters=false")
    assert not compilation.lighter_cpu_codegen()  # twice adds nothing


def test_the_flags_the_user_set_are_kept(env):
    env.setenv("JAX_PLATFORMS", "cpu")
    env.setenv("XLA_FLAGS", "--xla_backend_optimization_level=3")
    assert compilation.lighter_cpu_codegen()
    assert os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=3 --xla_cpu_use_fusion_emitters=false"
    env.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true --xla_backend_optimization_level=2")
    assert not compilation.lighter_cpu_codegen()
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true --xla_backend_optimization_level=2"


@pytest.mark.parametrize("platforms", ["cuda", "cuda,cpu", "tpu"])
def test_an_accelerator_platform_is_left_at_xlas_default(env, platforms):
    env.setenv("JAX_PLATFORMS", platforms)
    assert not compilation.cpu_only()
    assert not compilation.lighter_cpu_codegen()
    assert "XLA_FLAGS" not in os.environ


def test_without_platforms_the_installed_plugins_decide(env):
    env.delenv("JAX_PLATFORMS", raising=False)
    try:
        import jax_plugins
        plugins = [m.name for m in __import__("pkgutil").iter_modules(jax_plugins.__path__)]
    except ImportError:
        plugins = []
    import importlib.util

    expected = not plugins and importlib.util.find_spec("libtpu") is None
    assert compilation.cpu_only() == expected


@pytest.mark.slow
def test_importing_the_package_starts_no_backend_so_the_flag_still_acts():
    """XLA reads XLA_FLAGS when its first backend starts: the CLIs' imports must not start one."""
    code = textwrap.dedent("""
        import memonav_jax.train.__main__, memonav_jax.evaluate.__main__, memonav_jax.export
        from memonav_jax.train import job
        from memonav_jax.evaluate import batch
        from jax._src import xla_bridge
        print(xla_bridge.backends_are_initialized())
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.stdout.strip().splitlines()[-1] == "False"
