"""tools/bench_train.py and tools/bench_pieces.py run end to end on a tiny config (CPU)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))

import bench_pieces  # noqa: E402
import bench_train  # noqa: E402

from tests.helpers import TINY  # noqa: E402

PIECES = ["render", "f_loc", "f_vis_forward", "f_vis_grad", "agent_forward", "agent_grad"]


def json_lines(text: str) -> list[dict]:
    return [json.loads(x) for x in text.splitlines()]


def test_bench_train_reports_one_timed_run_and_its_progress(capsys):
    assert bench_train.main(["--config", "configs/quick.yaml", "--updates", "1", "--scenes", "1", *TINY]) == 0
    out = capsys.readouterr()
    (record,) = json_lines(out.out)
    assert record["env_steps_per_s"] > 0 and record["seconds_per_update"] > 0
    steps_per_update = record["num_envs"] * record["rollout_len"]
    assert steps_per_update / record["seconds_per_update"] == pytest.approx(record["env_steps_per_s"], rel=1e-12)
    assert "compiled in" in out.err and "timed update 1/1" in out.err
    # the cost analysis of the whole update sees each loop body once; the piece model sees every step
    assert record["model_gflop_per_env_step"] * 1e9 > record["xla_cost_tflop_per_update"] * 1e12 / steps_per_update
    model_gflop_per_s = record["model_gflop_per_env_step"] * record["env_steps_per_s"]
    assert record["model_tflop_per_s"] * 1e3 == pytest.approx(model_gflop_per_s, rel=1e-12)
    assert record["bf16_peak_share"] is None  # no bf16 peak is known for a CPU


def test_ppo_flop_model_adds_the_rollout_and_each_epochs_replay():
    gflop = dict(render=1.0, f_loc=10.0, f_vis_forward=100.0, f_vis_grad=1000.0,
                 agent_forward=1e4, agent_grad=1e5)
    rollout, replay = 1 + 10 + 100 + 1e4, 1 + 1000 + 1e5
    assert bench_pieces.ppo_gflop_per_env_step(gflop, epochs=2, remat=False) == rollout + 2 * replay
    assert bench_pieces.ppo_gflop_per_env_step(gflop, epochs=3, remat=True) == rollout + 3 * (replay + 100 + 1e4)


def test_bench_train_refuses_bad_input_with_a_message(capsys):
    assert bench_train.main(["--config", "configs/quick.yaml", "ppo.no_such_key=1"]) == 2
    assert "no_such_key" in capsys.readouterr().err


def test_bench_pieces_times_every_piece(capsys):
    args = ["--config", "configs/quick.yaml", "--panoramas", "8", "--envs", "4", "--repeats", "1", "--scenes", "1"]
    assert bench_pieces.main(args + TINY) == 0
    out = capsys.readouterr()
    assert "pool of 16 episodes ready" in out.err and "agent_grad: 4 items" in out.err
    lines = json_lines(out.out)
    assert [x["piece"] for x in lines] == PIECES
    assert [x["items"] for x in lines] == [8, 8, 8, 8, 4, 4]
    for x in lines:
        assert x["seconds"] > 0 and abs(x["us_per_item"] * x["items_per_s"] - 1e6) < 1e-3


def test_bench_pieces_cost_mode_counts_more_work_for_a_gradient(capsys):
    args = ["--config", "configs/quick.yaml", "--panoramas", "8", "--envs", "4", "--scenes", "1", "--cost"]
    assert bench_pieces.main(args + TINY) == 0
    cost = {x["piece"]: x for x in json_lines(capsys.readouterr().out)}
    assert list(cost) == PIECES
    assert cost["f_vis_grad"]["gflop_per_item"] > 1.5 * cost["f_vis_forward"]["gflop_per_item"] > 0
    assert cost["agent_grad"]["gflop_per_item"] > cost["agent_forward"]["gflop_per_item"] > 0


def test_bench_pieces_refuses_bad_input(capsys):
    assert bench_pieces.main(["--config", "configs/quick.yaml", "no_such.key=1"]) == 2
    assert "no_such" in capsys.readouterr().err
