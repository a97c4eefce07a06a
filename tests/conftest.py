"""Shared pytest setup: CPU-only JAX, a persistent compilation cache, small shared fixtures."""

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

from memonav_jax.compilation import lighter_cpu_codegen

lighter_cpu_codegen()  # before JAX starts its backend: the tests are bound by their compiles

import jax

# Tests compile the same small update functions several times (resume, CLI, export): cache them.
jax.config.update("jax_compilation_cache_dir", os.environ.get(
    "MEMONAV_TEST_JAX_CACHE", os.path.join(tempfile.gettempdir(), "memonav_jax_test_cache")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def pytest_collection_modifyitems(config, items):
    """The files of `tests.helpers.LONGEST_FIRST` first, in that order; the rest keep theirs."""
    from tests.helpers import LONGEST_FIRST

    rank = {path: i for i, path in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))  # stable: files stay whole
