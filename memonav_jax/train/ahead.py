"""Compilation ahead of time: the updates of the stages to come compile on host threads while the
earlier stages run.

A stage's update is one large XLA program (minutes to compile at the paper's sizes, one to two on
a 2-core CPU at the quick sizes), and compiling it needs only the shapes of its inputs, which are
known when the job starts.  `AheadCompiler.submit` lowers and compiles such a program in a
background thread; `AheadCompiler.take` hands the stage its compiled executable, waiting for it
if it is not ready yet.  Where the executable cannot take the stage's arguments (another shape,
dtype or sharding than the one it was compiled for) or its compilation failed, the stage falls
back to the jitted function, which compiles as before, and a warning says so.

On XLA:CPU a compile on one thread beside a persistent-cache write (or another compile) on a
second has crashed the process with SIGSEGV, so there `one_compile_at_a_time` makes every
compilation of the process take one lock: the ahead thread still compiles while the stage runs,
but never while the main thread compiles.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any


def default_workers() -> int:
    """Compile threads: one per four host cores, between 1 and 3 (XLA's compiler threads share them)."""
    return max(1, min(3, (os.cpu_count() or 1) // 4))


_COMPILE_LOCK = threading.RLock()


def one_compile_at_a_time() -> bool:
    """Makes the process's XLA compilations (and their persistent-cache reads and writes) take one
    lock, where JAX's backend is the CPU.  Idempotent.  -> whether compiles are serialised (False on
    an accelerator, or where this JAX has no `compile_or_get_cached` to wrap)."""
    import jax
    from jax._src import compiler

    if jax.default_backend() != "cpu":
        return False
    compile_fn = getattr(compiler, "compile_or_get_cached", None)
    if compile_fn is None:
        return False
    if getattr(compile_fn, "_memonav_serialised", False):
        return True

    def serialised(*args, **kwargs):
        with _COMPILE_LOCK:
            return compile_fn(*args, **kwargs)

    serialised._memonav_serialised = True
    compiler.compile_or_get_cached = serialised
    return True


def safe_to_compile_ahead() -> bool:
    """Whether programs may compile on a thread beside the main thread's: on an accelerator always;
    on the CPU once `one_compile_at_a_time` holds."""
    import jax

    return one_compile_at_a_time() or jax.default_backend() != "cpu"


def warn(message: str) -> None:
    print(f"W memonav_jax: {message}", file=sys.stderr, flush=True)


class CompiledOrJitted:
    """Calls a compiled executable; if its first call fails (a shape, dtype, sharding or device
    mismatch), falls back for good to the jitted function, which raises any error that is not one."""

    def __init__(self, name: str, compiled, jitted: Callable):
        self.name, self._compiled, self._jitted = name, compiled, jitted
        self._checked = False

    @property
    def uses_compiled(self) -> bool:
        return self._compiled is not None

    def __call__(self, *args):
        if self._compiled is None:
            return self._jitted(*args)
        if self._checked:
            return self._compiled(*args)
        try:
            out = self._compiled(*args)
        except Exception as exc:  # noqa: BLE001 -- a genuine error recurs in the jitted call below
            warn(f"the ahead-compiled {self.name} does not take this stage's arguments "
                 f"({type(exc).__name__}: {str(exc)[:200]}); compiling it again")
            self._compiled = None
            return self._jitted(*args)
        self._checked = True
        return out


class AheadCompiler:
    """Compiles programs on `workers` daemon threads, in the order they are submitted.

    Daemon threads, so that a job stopped by a signal or an error exits at once instead of waiting
    for a compilation nobody will use (XLA cannot cancel one).
    """

    def __init__(self, workers: int | None = None):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._futures: dict[str, Future] = {}
        self._lock = threading.Lock()
        self._threads = [threading.Thread(target=self._work, name=f"compile-{i}", daemon=True)
                         for i in range(workers or default_workers())]
        for thread in self._threads:
            thread.start()

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            future, build = item
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(build())
            except BaseException as exc:  # noqa: BLE001 -- handed to the stage, which falls back to jit
                future.set_exception(exc)

    def submit(self, name: str, build: Callable[[], Any]) -> None:
        """Queues `build()` (-> a `jax.stages.Compiled`) for a compile thread, under `name`."""
        future: Future = Future()
        with self._lock:
            self._futures[name] = future
        self._queue.put((future, build))

    def pending(self) -> tuple[str, ...]:
        """Names submitted and not yet taken."""
        with self._lock:
            return tuple(self._futures)

    def take(self, name: str, jitted: Callable) -> Callable:
        """The program `name` (waiting for its compilation), or `jitted` where none was submitted or
        the compilation failed."""
        with self._lock:
            future = self._futures.pop(name, None)
        if future is None:
            return jitted
        try:
            compiled = future.result()
        except Exception as exc:  # noqa: BLE001 -- the stage still runs: its jitted function compiles as before
            warn(f"compiling {name} ahead failed ({type(exc).__name__}: {str(exc)[:200]}); compiling it in the stage")
            return jitted
        return CompiledOrJitted(name, compiled, jitted)

    def close(self) -> None:
        """Cancels what has not started; a compilation in progress is left to its daemon thread."""
        with self._lock:
            futures, self._futures = list(self._futures.values()), {}
        for future in futures:
            future.cancel()
        for _ in self._threads:
            self._queue.put(None)
