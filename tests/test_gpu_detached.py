"""tools/gpu_detached.sh: a detached job outlives the call that launched it, and each wait call
brings back what the job has written so far."""

import os
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "gpu_detached.sh"

# A stand-in for gpu_run.sh: it logs training's end, then "evaluates", then ends.
FAKE_JOB = (
    "bash -c 'mkdir -p $OUT; sleep 1; echo train rc=0 > $OUT/timings_start.txt; "
    "sleep 2; echo {} > $OUT/eval.json; echo done >> $OUT/timings_start.txt'"
)


def _call(tmp_path, out, *args, **env):
    full_env = dict(os.environ, OUT=str(tmp_path / out), JOB_DIR=str(tmp_path / "job"),
                    RUN=str(tmp_path / "run"), POLL_S="0.2", JOB_CMD=FAKE_JOB, **env)
    result = subprocess.run(["bash", str(SCRIPT), *args], env=full_env, capture_output=True,
                            text=True, timeout=60)
    return result, tmp_path / out


def test_launch_returns_while_the_job_runs_and_wait_collects_its_outputs(tmp_path):
    launched, _ = _call(tmp_path, "out1", "launch", "0")
    assert launched.returncode == 0
    assert "launched job" in launched.stdout and "job still running" in launched.stdout
    until_training, out2 = _call(tmp_path, "out2", "wait", "30", UNTIL="train rc=")
    assert "job still running" in until_training.stdout
    assert "train rc=0" in (out2 / "tail_timings_start.txt").read_text()
    finished, out3 = _call(tmp_path, "out3", "wait", "30")
    assert "job done rc=0" in finished.stdout
    assert (out3 / "eval.json").read_text().strip() == "{}"


def test_a_second_launch_while_one_runs_is_refused(tmp_path):
    _call(tmp_path, "out1", "launch", "0")
    second, _ = _call(tmp_path, "out2", "launch", "0")
    assert second.returncode == 3 and "already running" in second.stdout
    _call(tmp_path, "out3", "wait", "30")


@pytest.mark.parametrize("action", ["start", ""])
def test_an_unknown_action_is_refused(tmp_path, action):
    result, _ = _call(tmp_path, "out", action, "1")
    assert result.returncode != 0
