"""tools/bench_train.py runs end to end on a tiny config (CPU); its FLOP model from the pieces."""

from __future__ import annotations

import json

import pytest

from tests.helpers import TINY
from tools import bench_pieces, bench_train


def json_lines(text: str) -> list[dict]:
    return [json.loads(x) for x in text.splitlines()]


def _bench(capsys, *args) -> tuple[dict, str]:
    assert bench_train.main(["--config", "configs/quick.yaml", "--updates", "1", "--scenes", "1", *args, *TINY]) == 0
    out = capsys.readouterr()
    (record,) = json_lines(out.out)
    return record, out.err


def test_bench_train_reports_one_timed_ppo_run_and_its_progress(capsys):
    record, err = _bench(capsys, "--stage", "ppo")
    assert (record["stage"], record["replay"]) == ("ppo", "parallel")
    assert record["env_steps_per_update"] == 4 * 5  # TINY: ppo.num_envs=4, ppo.rollout_len=5
    assert record["env_steps_per_s"] > 0 and record["seconds_per_update"] > 0
    assert "compiled in" in err and "timed update 1/1" in err and "parallel replay" in err
    assert record["first_update_s"] >= record["compile_s"] > record["lower_s"] > 0  # compile includes lowering
    assert record["stablehlo_lines"] > 1000 and "StableHLO lines" in err
    assert record["peak_bytes"] is None  # the CPU backend keeps no memory statistics
    # the cost analysis of the whole update sees each loop body once; the piece model sees every step
    steps_per_update = record["env_steps_per_update"]
    assert record["model_gflop_per_env_step"] * 1e9 > record["xla_cost_tflop_per_update"] * 1e12 / steps_per_update
    assert record["model_tflop_per_s"] > 0
    assert record["bf16_peak_share"] is None  # no bf16 peak is known for a CPU


@pytest.mark.slow
def test_bench_train_times_a_bc_update_with_the_scan_replay(capsys):
    record, err = _bench(capsys, "--stage", "bc", "--replay", "scan")
    assert (record["stage"], record["replay"]) == ("bc", "scan")
    assert record["env_steps_per_update"] == 4 * 6  # TINY: bc.num_envs=4, bc.clip_len=6
    assert record["num_envs"] == 4 and record["env_steps_per_s"] > 0 and "scan replay" in err


@pytest.mark.slow
def test_bench_train_times_a_dagger_update(capsys):
    record, err = _bench(capsys, "--stage", "dagger", "--no-flops")
    assert (record["stage"], record["replay"]) == ("dagger", "parallel")
    assert record["env_steps_per_update"] == 4 * 5  # TINY: dagger.num_envs=4, dagger.rollout_len=5
    assert record["num_envs"] == 4 and record["env_steps_per_s"] > 0 and "timed update 1/1" in err


def test_bc_flop_model_counts_the_expert_render_and_the_rematerialised_replay():
    gflop = dict(render=1.0, f_loc=10.0, f_vis_forward=100.0, f_vis_grad=1000.0, agent_forward=1e4, agent_grad=1e5)
    expert, replay = 1 + 10, 1 + 1000 + 1e5
    rematerialised = 1 + 100 + 1e4
    assert bench_train.bc_gflop_per_env_step(gflop) == expert + replay + rematerialised


def test_bench_train_refuses_a_parallel_replay_where_it_is_not_exact(capsys):
    assert bench_train.main(["--config", "configs/quick.yaml", "--replay", "parallel", "agent.ltm=recurrent"]) == 2
    assert "scan replay" in capsys.readouterr().err


def test_ppo_flop_model_adds_the_rollout_and_each_epochs_replay():
    gflop = dict(render=1.0, f_loc=10.0, f_vis_forward=100.0, f_vis_grad=1000.0,
                 agent_forward=1e4, agent_grad=1e5)
    rollout, replay = 1 + 10 + 100 + 1e4, 1 + 1000 + 1e5
    assert bench_pieces.ppo_gflop_per_env_step(gflop, epochs=2, remat=False) == rollout + 2 * replay
    assert bench_pieces.ppo_gflop_per_env_step(gflop, epochs=3, remat=True) == rollout + 3 * (replay + 100 + 1e4)


def test_bench_train_refuses_bad_input_with_a_message(capsys):
    assert bench_train.main(["--config", "configs/quick.yaml", "ppo.no_such_key=1"]) == 2
    assert "no_such_key" in capsys.readouterr().err
