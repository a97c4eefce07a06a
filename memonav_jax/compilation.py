"""How XLA compiles our programs: a lighter LLVM level on CPU-only hosts, and the persistent cache.

On a CPU a short job is bound by its compiles (docs/PERFORMANCE.md: the quick run compiles each
stage's update for about a minute on 2 cores).  XLA's CPU backend spends most of that in LLVM's
optimisation passes at level 3; at level 1 the same BC update of configs/quick.yaml compiles 14 %
faster and runs as fast (1.37 s against 1.46 s per update).  `lighter_cpu_codegen` sets that level
through ``XLA_FLAGS``, which XLA reads once, when its first backend starts: so it must run before
any JAX computation, and it acts only where the CPU is the only backend JAX can pick (an
accelerator's code generation is left at XLA's default).  A level the user put in ``XLA_FLAGS``
is kept.  This module imports only the standard library until `use_compilation_cache` is called.
"""

from __future__ import annotations

import importlib.util
import os
import pkgutil

CPU_LLVM_LEVEL = 1
LEVEL_FLAG = "--xla_backend_optimization_level"


def cpu_only() -> bool:
    """True where JAX can start only its CPU backend: ``JAX_PLATFORMS=cpu``, or no accelerator plugin
    (``jax_plugins.*``, ``libtpu``) is installed."""
    platforms = os.environ.get("JAX_PLATFORMS", "").strip().lower()
    if platforms:
        return platforms == "cpu"
    if importlib.util.find_spec("libtpu") is not None:
        return False
    try:
        import jax_plugins
    except ImportError:
        return True
    return not any(pkgutil.iter_modules(jax_plugins.__path__))


def lighter_cpu_codegen(level: int = CPU_LLVM_LEVEL) -> bool:
    """Adds ``--xla_backend_optimization_level=<level>`` to ``XLA_FLAGS`` on a CPU-only host, unless
    the flag is there already.  Call before any JAX computation.  -> whether it was added."""
    flags = os.environ.get("XLA_FLAGS", "")
    if LEVEL_FLAG in flags or not cpu_only():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {LEVEL_FLAG}={level}".strip()
    return True


def use_compilation_cache() -> None:
    """Keeps compiled programs in a persistent cache, so a second run (or a resumed one) skips
    compiling: $JAX_COMPILATION_CACHE_DIR when set, else $MEMONAV_CACHE/jax (default
    ~/.cache/memonav_jax/jax)."""
    import jax

    if jax.config.jax_compilation_cache_dir is None:
        root = os.environ.get("MEMONAV_CACHE") or os.path.join("~", ".cache", "memonav_jax")
        jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.expanduser(root), "jax"))
