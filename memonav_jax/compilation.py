"""How XLA compiles our programs: lighter CPU code generation on CPU-only hosts, and the persistent cache.

On a CPU a short job is bound by its compiles (docs/PERFORMANCE.md: the quick run compiles each
stage's update for about a minute on 2 cores).  XLA's CPU backend spends most of that in LLVM's
optimisation passes at level 3 and in its fusion emitters.  At LLVM level 1 the same BC update of
configs/quick.yaml compiles 14 % faster and runs as fast (1.37 s against 1.46 s per update); with
the fusion emitters off as well, a TINY BC + PPO job takes 155 s instead of 195 s, its updates as
fast, F_vis's convolutions 15-35 % slower (docs/PERFORMANCE.md).  `lighter_cpu_codegen`
sets both through ``XLA_FLAGS``, which XLA reads once, when its first backend starts: so it must
run before any JAX computation, and it acts only where the CPU is the only backend JAX can pick
(an accelerator's code generation is left at XLA's default).  A flag the user put in
``XLA_FLAGS`` is kept.  This module imports only the standard library until
`use_compilation_cache` is called.
"""

from __future__ import annotations

import importlib.util
import os
import pkgutil

CPU_LLVM_LEVEL = 1
LEVEL_FLAG = "--xla_backend_optimization_level"
FUSION_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters"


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
    """Adds ``--xla_backend_optimization_level=<level>`` and ``--xla_cpu_use_fusion_emitters=false``
    to ``XLA_FLAGS`` on a CPU-only host, each unless the flag is there already.  Call before any JAX
    computation.  -> whether one was added."""
    if not cpu_only():
        return False
    flags = os.environ.get("XLA_FLAGS", "")
    added = [f"{name}={value}" for name, value in ((LEVEL_FLAG, level), (FUSION_EMITTERS_FLAG, "false"))
             if name not in flags]
    if added:
        os.environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()
    return bool(added)


def use_compilation_cache() -> None:
    """Keeps compiled programs in a persistent cache, so a second run (or a resumed one) skips
    compiling: $JAX_COMPILATION_CACHE_DIR when set, else $MEMONAV_CACHE/jax (default
    ~/.cache/memonav_jax/jax)."""
    import jax

    if jax.config.jax_compilation_cache_dir is None:
        root = os.environ.get("MEMONAV_CACHE") or os.path.join("~", ".cache", "memonav_jax")
        jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.expanduser(root), "jax"))
