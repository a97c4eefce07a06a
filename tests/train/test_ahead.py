"""Compilation ahead of time: the compiled program is used, a mismatch or a failure falls back to jit."""

from __future__ import annotations

import threading

import jax
import jax.numpy as jnp
import numpy as np

from memonav_jax.train.ahead import AheadCompiler, CompiledOrJitted


def double(x):
    return 2 * x


def test_the_program_compiled_ahead_is_used_and_gives_the_jitted_result():
    jitted = jax.jit(double)
    ahead = AheadCompiler(workers=1)
    ahead.submit("double", lambda: jitted.lower(jax.ShapeDtypeStruct((3,), jnp.float32)).compile())
    assert ahead.pending() == ("double",)
    program = ahead.take("double", jitted)
    assert isinstance(program, CompiledOrJitted) and program.uses_compiled
    x = jnp.arange(3.0)
    np.testing.assert_array_equal(program(x), jitted(x))
    np.testing.assert_array_equal(program(x + 1), 2 * (x + 1))
    assert program.uses_compiled and ahead.pending() == ()
    ahead.close()


def test_arguments_of_another_shape_fall_back_to_jit_with_a_warning(capsys):
    jitted = jax.jit(double)
    ahead = AheadCompiler(workers=1)
    ahead.submit("double", lambda: jitted.lower(jax.ShapeDtypeStruct((3,), jnp.float32)).compile())
    program = ahead.take("double", jitted)
    np.testing.assert_array_equal(program(jnp.ones(5)), 2 * np.ones(5))
    assert not program.uses_compiled
    assert "ahead-compiled double does not take" in capsys.readouterr().err
    ahead.close()


def test_a_failed_compilation_hands_back_the_jitted_function_with_a_warning(capsys):
    def broken():
        raise RuntimeError("out of host memory")

    ahead = AheadCompiler(workers=1)
    ahead.submit("update", broken)
    jitted = jax.jit(double)
    assert ahead.take("update", jitted) is jitted
    err = capsys.readouterr().err
    assert "compiling update ahead failed (RuntimeError: out of host memory)" in err
    ahead.close()


def test_a_name_never_submitted_is_the_jitted_function():
    jitted = jax.jit(double)
    assert AheadCompiler(workers=1).take("ppo/update", jitted) is jitted


def test_programs_compile_in_submission_order_and_close_cancels_what_has_not_started():
    started, running, release = [], threading.Event(), threading.Event()

    def build(name):
        def run():
            started.append(name)
            running.set()
            release.wait(10)
            return name
        return run

    ahead = AheadCompiler(workers=1)
    for name in ("bc", "dagger", "ppo"):
        ahead.submit(name, build(name))
    assert running.wait(10)
    ahead.close()  # "bc" is compiling; "dagger" and "ppo" are cancelled
    release.set()
    for thread in ahead._threads:
        thread.join(10)
    assert started == ["bc"] and ahead.pending() == ()


def test_cpu_compiles_of_two_threads_never_overlap(monkeypatch):
    from jax._src import compiler

    from memonav_jax.train import ahead

    passed, running, most = compiler.compile_or_get_cached, [0], [0]

    def watched(*args, **kwargs):
        running[0] += 1
        most[0] = max(most[0], running[0])
        try:
            threading.Event().wait(0.05)  # long enough for another thread to come in
            return passed(*args, **kwargs)
        finally:
            running[0] -= 1

    monkeypatch.setattr(compiler, "compile_or_get_cached", watched)
    assert ahead.one_compile_at_a_time() and ahead.one_compile_at_a_time() and ahead.safe_to_compile_ahead()
    assert compiler.compile_or_get_cached is not watched  # wrapped once, not twice

    def compile_one(i):
        jax.jit(lambda x: x * i + i).lower(jax.ShapeDtypeStruct((i + 2,), jnp.float32)).compile()

    threads = [threading.Thread(target=compile_one, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert most[0] == 1
