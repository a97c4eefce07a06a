"""Timing shared by the benchmarks: compile once, then time calls that are waited for.

JAX dispatches asynchronously, so every clock reading here follows a `jax.block_until_ready`
on the outputs; a compile is timed apart from the calls (`timed`), or absorbed by a warm-up
call that is not timed (`best_seconds_per_step`).  jax is imported on first use, so a tool's
`--help` and its environment set-up come before jax loads.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple


class Timing(NamedTuple):
    compile_s: float  # lowering + XLA compilation of the jitted function
    seconds: float  # mean seconds per call, over the timed calls
    output: Any  # the last call's output


def timed(fn: Callable, args: tuple, repeats: int) -> Timing:
    """Compiles `jax.jit(fn)` for `args`, runs it once untimed, then times `repeats` calls."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    import jax

    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    out = jax.block_until_ready(compiled(*args))
    start = time.perf_counter()
    for _ in range(repeats):
        out = compiled(*args)
    jax.block_until_ready(out)
    return Timing(compile_s, (time.perf_counter() - start) / repeats, out)


def best_seconds_per_step(advance: Callable, carry: Any, steps: int, repeats: int) -> float:
    """Best seconds per `carry = advance(carry)` over `repeats` runs of `steps` calls each, after
    one untimed call (the compile and warm-up)."""
    if steps < 1 or repeats < 1:
        raise ValueError(f"steps and repeats must be >= 1, got steps={steps}, repeats={repeats}")
    import jax

    carry = jax.block_until_ready(advance(carry))
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            carry = advance(carry)
        jax.block_until_ready(carry)
        best = min(best, (time.perf_counter() - start) / steps)
    return best


def progress(message: str, start: float, tool: str) -> None:
    """`[tool  seconds since start] message` on stderr, so a run cut short shows how far it got."""
    print(f"[{tool} {time.perf_counter() - start:7.1f} s] {message}", file=sys.stderr, flush=True)
