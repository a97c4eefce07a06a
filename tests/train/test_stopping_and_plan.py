"""Stop signals (in-process), the start-up plan, and metrics.jsonl repair after a kill."""

from __future__ import annotations

import json
import os
import re
import signal

import jax
import pytest

from memonav_jax.config import load_config, stage_lengths
from memonav_jax.train import job as job_lib
from memonav_jax.train.logging import RunLogger, drop_records_after
from memonav_jax.train.plan import cpu_warning, plan_lines, scene_generation_note
from memonav_jax.train.stopping import Interrupted, StopSignals


def test_a_signal_before_training_stops_at_once_and_one_during_training_is_a_request():
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)  # SIG_IGN in a background job
    with StopSignals() as signals:
        with pytest.raises(Interrupted) as stop:
            os.kill(os.getpid(), signal.SIGTERM)
        assert (stop.value.exit_code, stop.value.checkpointed) == (143, False)
        signals.armed = True
        os.kill(os.getpid(), signal.SIGINT)
        assert signals.received == signal.SIGINT
        with pytest.raises(Interrupted) as again:  # a second signal does not wait for the update
            os.kill(os.getpid(), signal.SIGINT)
        assert again.value.exit_code == 130
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before  # restored


def test_plan_names_devices_run_dir_and_each_stage_with_env_steps(tmp_path):
    cfg = load_config("configs/quick.yaml")
    lines = plan_lines(cfg, tmp_path, jax.devices(), stage_lengths(cfg))
    text = "\n".join(lines)
    assert "devices: 1 × cpu" in text and f"run dir: {tmp_path}" in text
    bc_envs = cfg.bc.num_envs * cfg.bc.clip_len
    assert re.search(rf"bc +{cfg.bc.updates:,} updates × {bc_envs:,} env-steps = {cfg.bc.updates * bc_envs:,} env-steps",
                     text)
    assert re.search(rf"pretrain +{cfg.pretrain.steps:,} steps × {cfg.pretrain.batch} panorama pairs", text)
    assert "warning" not in text  # the quick config is CPU-sized


def test_plan_points_a_cpu_user_of_the_default_config_to_the_quick_one():
    cfg = load_config(None)
    assert "configs/quick.yaml" in cpu_warning(cfg, stage_lengths(cfg))
    resumed = plan_lines(cfg, "runs/x", jax.devices(), stage_lengths(cfg), {"stage": "bc", "stage_update": 7})
    assert any("pretrain" in x and "(done)" in x for x in resumed)
    assert any("resuming after update 7" in x for x in resumed)


def test_scene_generation_is_announced_only_when_the_cache_lacks_the_bank(tmp_path, monkeypatch):
    monkeypatch.setenv("MEMONAV_CACHE", str(tmp_path))
    cfg = load_config(None, ["scenes.train_count=3", "scenes.val_count=2"])
    assert "generating 3 train + 2 val houses" in scene_generation_note(cfg)
    assert scene_generation_note(load_config("configs/quick.yaml")) is None  # a room is not generated


def test_resume_drops_later_records_and_a_line_cut_short_by_a_kill(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(json.dumps({"step": s, "x": 1.0}) + "\n" for s in (1, 2, 3)) + '{"step": 4, "x')
    drop_records_after(path, 2)
    assert [json.loads(x)["step"] for x in path.read_text().splitlines()] == [1, 2]
    RunLogger(tmp_path, tensorboard=False).close()  # a new run in the same directory starts a new log
    assert path.read_text() == ""


@pytest.mark.parametrize("stage, completed, expected", [
    ("ppo", True, True),    # the last stage checkpointed at its end
    ("ppo", False, False),  # stopped inside the last stage (run.time_limit_s)
    ("bc", True, False),    # between stages: PPO still to run
])
def test_run_finished_reads_the_latest_checkpoint(tmp_path, stage, completed, expected):
    import numpy as np

    from memonav_jax import configlib
    from memonav_jax.checkpoint import Checkpointer
    from memonav_jax.config import load_config
    from memonav_jax.checkpoint import run_finished

    cfg = load_config("configs/quick.yaml", ["run.stages=[bc, ppo]"])
    meta = {"stage": stage, "stage_update": 3, "completed": completed, "config": configlib.to_dict(cfg)}
    assert not run_finished(tmp_path)  # no checkpoint yet
    Checkpointer(tmp_path / "checkpoints").save(3, {"update": np.int32(3)}, meta)
    assert run_finished(tmp_path) is expected


def test_a_missing_tensorboardx_is_a_warning_and_the_metrics_still_go_to_jsonl(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import fails as if not installed
    logger = RunLogger(tmp_path, tensorboard=True)
    logger.log(1, {"bc/accuracy": 0.5})
    logger.close()
    assert "tensorboardX is not installed" in capsys.readouterr().err
    assert json.loads((tmp_path / "metrics.jsonl").read_text()) == {"step": 1, "bc/accuracy": 0.5}


def test_the_process_exits_at_once_only_while_a_compile_thread_is_alive():
    import threading

    from memonav_jax.train.__main__ import exit_now_if_compiling

    idle = threading.Thread(target=lambda: None, name="compile-0")  # never started: not alive
    release = threading.Event()
    busy = threading.Thread(target=release.wait, name="compile-1", daemon=True)
    other = threading.Thread(target=release.wait, name="loader", daemon=True)
    busy.start()
    other.start()
    exits = []
    try:
        exit_now_if_compiling(130, exit_process=exits.append, threads=lambda: [idle, other])
        assert exits == []  # no live compile thread: the normal interpreter shutdown
        exit_now_if_compiling(130, exit_process=exits.append, threads=lambda: [idle, other, busy])
    finally:
        release.set()
        busy.join()
        other.join()
    assert exits == [130]
