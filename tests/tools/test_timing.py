"""tools/timing.py against a host clock and a host call counter: every call is waited for and
counted, the compile is not one of the timed calls."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import pytest

from tools import timing

PAUSE_S = 0.05


def counting_sleeper(calls: list):
    """x -> x + 1 through a host callback that sleeps PAUSE_S and records each call."""

    def host(x):
        calls.append(1)
        time.sleep(PAUSE_S)
        return x

    return lambda x: jax.pure_callback(host, jax.ShapeDtypeStruct(x.shape, x.dtype), x) + 1


def test_timed_runs_once_untimed_then_times_each_call_to_its_end():
    calls = []
    result = timing.timed(counting_sleeper(calls), (jnp.zeros(3),), repeats=3)
    assert len(calls) == 1 + 3  # the warm-up call and the timed ones; compiling runs nothing
    assert PAUSE_S <= result.seconds < 1.0 and result.compile_s > 0
    assert result.output.tolist() == [1.0, 1.0, 1.0]


def test_best_seconds_per_step_threads_the_carry_and_waits_for_it():
    calls = []
    step = jax.jit(counting_sleeper(calls))
    best = timing.best_seconds_per_step(step, jnp.zeros(()), steps=2, repeats=2)
    assert len(calls) == 1 + 2 * 2
    assert PAUSE_S <= best < 1.0


def test_bad_counts_are_refused():
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        timing.timed(lambda x: x, (jnp.zeros(1),), repeats=0)
    with pytest.raises(ValueError, match="steps and repeats"):
        timing.best_seconds_per_step(lambda c: c, 0, steps=0, repeats=1)


def test_progress_names_the_tool_and_the_seconds_since_start(capsys):
    timing.progress("compiled", time.perf_counter() - 2.0, "bench_x")
    err = capsys.readouterr().err
    assert err.startswith("[bench_x ") and err.rstrip().endswith("s] compiled")
    assert 2.0 <= float(err.split()[1]) < 10.0
