"""A training job in a subprocess: SIGINT / SIGTERM checkpoint and exit cleanly; SIGKILL in
pretraining then --resume reproduces the uninterrupted run (parameters and metrics.jsonl; BC and
PPO killed and resumed: tests/train/test_train_job.py)."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from memonav_jax.train import job as job_lib
from tests.helpers import assert_trees_equal, latest_checkpoint, start_training, tiny_config, wait_for
from tests.helpers import training_output as output

pytestmark = pytest.mark.slow  # SIGINT / SIGTERM / SIGKILL: no run is lost

TIMING_SUFFIXES = ("/sps", "_s")  # wall-clock measures differ between runs; every other value must not


def records(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.is_file() else []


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


def test_sigkill_mid_pretraining_then_resume_reproduces_the_uninterrupted_run(tmp_path):
    """(The same for BC and PPO: tests/train/test_train_job.py, against its uninterrupted run.)"""
    stages = ("run.stages=[pretrain]", "pretrain.steps=10", "pretrain.eval_every=5", "run.checkpoint_every=2")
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
