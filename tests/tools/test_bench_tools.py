"""tools/bench_train.py runs end to end on a tiny config (CPU); its FLOP model from the pieces."""

from __future__ import annotations

import json

import pytest

from tests.helpers import TINY
from tools import bench_pieces, bench_train


def json_lines(text: str) -> list[dict]:
    return [json.loads(x) for x in text.splitlines()]


def _bench_all(capsys, *args) -> tuple[list[dict], str]:
    argv = ["--config", "configs/quick.yaml", "--updates", "1", "--scenes", "1", "--pool-size", "16", *args, *TINY]
    assert bench_train.main(argv) == 0
    out = capsys.readouterr()
    return json_lines(out.out), out.err


def _bench(capsys, *args) -> tuple[dict, str]:
    (record,), err = _bench_all(capsys, *args)
    return record, err


@pytest.mark.slow
@pytest.mark.ci
def test_bench_train_reports_one_timed_ppo_run_and_its_progress(capsys):
    record, err = _bench(capsys, "--stage", "ppo")
    assert (record["stage"], record["replay"]) == ("ppo", "parallel")
    assert record["env_steps_per_update"] == 4 * 5  # TINY: ppo.num_envs=4, ppo.rollout_len=5
    assert record["env_steps_per_s"] > 0 and record["seconds_per_update"] > 0
    assert "compiled in" in err and "timed update 1/1" in err and "parallel replay" in err
    assert record["first_update_s"] > record["compile_s"] + record["lower_s"] and record["lower_s"] > 0
    assert record["compiled_together_ready_s"] >= record["compile_s"]
    assert record["update_memory_bytes"] > 0
    assert record["stablehlo_lines"] > 1000 and "StableHLO lines" in err
    assert record["peak_bytes"] is None  # the CPU backend keeps no memory statistics
    # the cost analysis of the whole update sees each loop body once; the piece model sees every step
    steps_per_update = record["env_steps_per_update"]
    assert record["model_gflop_per_env_step"] * 1e9 > record["xla_cost_tflop_per_update"] * 1e12 / steps_per_update
    assert record["model_tflop_per_s"] > 0
    # counted before the update compiles: a run cut short while compiling keeps its FLOP count in the log
    assert err.index("model FLOPs") < err.index("compiled in")
    assert record["bf16_peak_share"] is None  # no bf16 peak is known for a CPU


@pytest.mark.slow
def test_bench_train_times_every_case_of_one_process_compiled_together(capsys):
    records, err = _bench_all(capsys, "--stage", "bc", "dagger", "--replay", "parallel", "scan", "--no-flops")
    cases = [(r["stage"], r["replay"]) for r in records]
    assert cases == [("bc", "parallel"), ("bc", "scan"), ("dagger", "parallel"), ("dagger", "scan")]
    by_case = dict(zip(cases, records))
    assert by_case["dagger", "scan"]["env_steps_per_update"] == 4 * 5  # TINY: dagger 4 envs × 5 steps
    assert by_case["bc", "scan"]["env_steps_per_update"] == 4 * 6  # TINY: bc 4 envs × 6 steps
    # the two replays are different programs, each compiled once
    assert by_case["bc", "parallel"]["stablehlo_lines"] != by_case["bc", "scan"]["stablehlo_lines"]
    assert err.count("compiled in") == 4 and "compiling 4 update(s) one after another" in err  # CPU: serially
    assert all(r["env_steps_per_s"] > 0 and r["model_gflop_per_env_step"] is None for r in records)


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
    with pytest.raises(SystemExit):
        bench_train.main(["--config", "configs/quick.yaml", "--pool-size", "0"])
    assert "--pool-size must be >= 1" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.ci
def test_lower_only_sizes_each_program_without_compiling_it(capsys):
    records, err = _bench_all(capsys, "--stage", "bc", "ppo", "--lower-only")
    assert [r["stage"] for r in records] == ["bc", "ppo"]
    assert all(r["stablehlo_lines"] > 1000 and r["lower_s"] > 0 for r in records)
    assert "compil" not in err and "env-steps/s" not in err


@pytest.mark.slow
@pytest.mark.ci
def test_one_at_a_time_times_each_case_before_the_next_compiles(capsys, monkeypatch):
    calls = []

    def lower_and_compile(cases, params, begin):
        calls.extend(("compile", case.name) for case in cases)
        return [{"case": case.name} for case in cases]

    def time_case(case, built, params, updates, begin):
        assert built == {"case": case.name}
        calls.append(("time", case.name))
        return {"stage": case.stage, "env_steps_per_s": 1.0, "devices": 1}

    monkeypatch.setattr(bench_train, "lower_and_compile", lower_and_compile)
    monkeypatch.setattr(bench_train, "time_case", time_case)
    records, _ = _bench_all(capsys, "--stage", "bc", "--replay", "parallel", "scan", "--no-flops", "--one-at-a-time")
    names = [name for _, name in calls[::2]]
    assert len(names) == 2 and names[0] != names[1]
    assert calls == [("compile", names[0]), ("time", names[0]), ("compile", names[1]), ("time", names[1])]
    assert [r["stage"] for r in records] == ["bc", "bc"]
