"""A training job in a subprocess: SIGINT / SIGTERM checkpoint and exit cleanly; SIGKILL then
--resume reproduces the uninterrupted run (parameters and metrics.jsonl)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import pytest

from memonav_jax.checkpoint import Checkpointer
from memonav_jax.train import job as job_lib
from tests.helpers import TINY, assert_trees_equal, tiny_config

pytestmark = pytest.mark.slow  # SIGINT / SIGTERM / SIGKILL: no run is lost

REPO = Path(__file__).resolve().parents[2]
TIMING_SUFFIXES = ("/sps", "_s")  # wall-clock measures differ between runs; every other value must not



def start_training(run_dir: Path, *overrides: str) -> subprocess.Popen:
    """`python -m memonav_jax.train` on the tiny config, sharing the tests' compilation cache (one
    agent for every run here, so that a program one test compiles is a cache hit in the later ones); its stdout and stderr go to files beside `run_dir` (a pipe nobody reads would block it)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir)
    command = [sys.executable, "-m", "memonav_jax.train", "--config", "configs/quick.yaml", "--run-dir", str(run_dir),
               "--no-tensorboard", *TINY, *overrides]
    with open(f"{run_dir}.out", "w") as out, open(f"{run_dir}.err", "w") as err:
        return subprocess.Popen(command, cwd=REPO, env=env, stdout=out, stderr=err)


def output(run_dir: Path) -> tuple[str, str]:
    """(stdout, stderr) of the training started by `start_training(run_dir)`."""
    return Path(f"{run_dir}.out").read_text(), Path(f"{run_dir}.err").read_text()


def wait_for(condition, process: subprocess.Popen, what: str, timeout_s: float = 1200.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if process.poll() is not None:
            pytest.fail(f"training exited ({process.returncode}) before {what}:\n{process.args}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"no {what} within {timeout_s:.0f} s")
        time.sleep(0.05)


def records(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.is_file() else []


def latest_checkpoint(run_dir: Path) -> int | None:
    folder = run_dir / "checkpoints"
    return Checkpointer(folder, create=False).latest_step() if folder.is_dir() else None


# pretraining's loop and the policy stages' loop each stop at their update boundary
@pytest.mark.parametrize("number, exit_code, stage", [(signal.SIGINT, 130, "pretrain"), (signal.SIGTERM, 143, "bc")])
def test_stop_signal_checkpoints_at_the_next_update_and_prints_the_resume_command(tmp_path, number, exit_code, stage):
    run_dir = tmp_path / "run"
    length = "pretrain.steps=500" if stage == "pretrain" else "bc.updates=500"
    process = start_training(run_dir, f"run.stages=[{stage}]", length, "run.checkpoint_every=1000",
                             "pretrain.eval_every=1000")
    wait_for(lambda: len(records(run_dir)) >= 2, process, "the second logged update")
    process.send_signal(number)
    process.wait(timeout=120)
    out, err = output(run_dir)
    assert process.returncode == exit_code, err[-3000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    step = latest_checkpoint(run_dir)
    assert step is not None and 2 <= step < 500  # saved off the checkpoint cadence, at the stop
    assert f"stopped by {signal.Signals(number).name} with a checkpoint at step {step}" in out
    assert f"python -m memonav_jax.train --run-dir {run_dir} --resume" in out
    assert [r["step"] for r in records(run_dir)][:step] == list(range(1, step + 1))
    assert f"run dir: {run_dir}" in err and stage in err  # the start-up plan


def test_a_stop_signal_does_not_wait_for_the_compilation_of_a_later_stage(tmp_path):
    """SIGINT in pretraining while BC and PPO compile on the ahead-of-time threads: the job exits
    at once with its checkpoint (those threads are daemons; XLA cannot cancel a compilation)."""
    run_dir = tmp_path / "run"
    process = start_training(run_dir, "run.stages=[pretrain,bc,ppo]", "pretrain.steps=500",
                             "run.checkpoint_every=1000", "pretrain.eval_every=1000")
    wait_for(lambda: len(records(run_dir)) >= 2, process, "the second logged update")
    process.send_signal(signal.SIGINT)
    started = time.monotonic()
    process.wait(timeout=120)
    out, err = output(run_dir)
    assert process.returncode == 130, err[-3000:]
    assert time.monotonic() - started < 30
    assert "Traceback" not in err and "Fatal" not in err
    assert "with a checkpoint at step" in out


def comparable(record: dict) -> dict:
    return {k: v for k, v in record.items() if not k.endswith(TIMING_SUFFIXES)}


@pytest.mark.parametrize("stages", [("run.stages=[pretrain]", "pretrain.steps=10", "pretrain.eval_every=5"),
                                    ("run.stages=[bc,ppo]", "bc.updates=6", "ppo.updates=4")])
def test_sigkill_mid_update_then_resume_reproduces_the_uninterrupted_run(tmp_path, stages):
    stages = (*stages, "run.checkpoint_every=2")
    expected = job_lib.run(tiny_config(*stages), tmp_path / "full", tensorboard=False)
    killed = tmp_path / "killed"
    process = start_training(killed, *stages)
    wait_for(lambda: latest_checkpoint(killed) is not None, process, "the first checkpoint")
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert latest_checkpoint(killed) < 10
    resumed = job_lib.run(tiny_config(*stages), killed, resume=True, tensorboard=False)
    assert_trees_equal(resumed, expected)  # the policy and F_loc variables
    full, again = records(tmp_path / "full"), records(killed)
    assert [r["step"] for r in again] == [r["step"] for r in full] == list(range(1, 11))
    assert [comparable(r) for r in again] == [comparable(r) for r in full]
