"""Data parallelism on 4 CPU devices equals 1 device (run in a subprocess: XLA_FLAGS is global)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from memonav_jax import parallel

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_four_devices_equal_one():
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()  # + the tests' level
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu",
               JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir or "")
    out = subprocess.run([sys.executable, "-m", "tests.integration.multidevice_check"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    diffs = json.loads(out.stdout.strip().splitlines()[-1])
    # Adam turns reduction-order differences of near-zero gradients into a few % of one step (lr 1e-3,
    # 5.3e-5 seen); gradients averaged wrongly over the devices move parameters by whole steps
    assert diffs["bc"] < 1e-4 and diffs["ppo"] < 1e-4, diffs
    assert diffs["evaluate_pool"] < 1e-5, diffs


def test_uneven_env_count_is_a_clear_error():
    mesh = parallel.make_mesh(1)
    parallel.check_divisible(7, mesh)
    with pytest.raises(ValueError, match="does not divide evenly over 4 devices"):
        parallel.check_divisible(7, type("FakeMesh", (), {"size": 4})())


def test_more_devices_than_visible_is_a_clear_error():
    with pytest.raises(ValueError, match="only 1 are visible"):
        parallel.make_mesh(64)
