"""tools/bench_train.py runs end to end on a tiny config (CPU); its FLOP model from the pieces."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

from tests.helpers import TINY
from tools import bench_pieces, bench_train

BENCH = ["--config", "configs/quick.yaml", "--updates", "1", "--scenes", "1", "--pool-size", "16"]
# Every run here: TINY, the same in each run so that they share programs.
CONFIG = list(TINY)


def json_lines(text: str) -> list[dict]:
    return [json.loads(x) for x in text.splitlines()]


def _bench_all(capsys, *args) -> tuple[list[dict], str]:
    assert bench_train.main(BENCH + list(args) + CONFIG) == 0
    out = capsys.readouterr()
    return json_lines(out.out), out.err


@pytest.fixture(scope="module")
def ppo_both_replays() -> tuple[list[dict], str]:
    """One timed run of a PPO update with either replay, compiled together, with the model's FLOPs:
    (its JSON lines, its log).  Minutes on CPU: the two updates and the pieces of the FLOP count."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = bench_train.main(BENCH + ["--stage", "ppo", "--replay", "parallel", "scan"] + CONFIG)
    assert status == 0, err.getvalue()
    return json_lines(out.getvalue()), err.getvalue()


@pytest.mark.slow
@pytest.mark.parametrize("replay", ["parallel", "scan"])
def test_bench_train_reports_one_timed_ppo_run_and_its_progress(ppo_both_replays, replay):
    records, err = ppo_both_replays
    record = {r["replay"]: r for r in records}[replay]
    assert record["stage"] == "ppo"
    assert record["env_steps_per_update"] == 4 * 5  # TINY: ppo.num_envs=4, ppo.rollout_len=5
    assert record["env_steps_per_s"] > 0 and record["seconds_per_update"] > 0
    assert f"ppo ({replay} replay): compiled in" in err and f"ppo ({replay} replay): timed update 1/1" in err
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
def test_bench_train_times_every_case_of_one_process_compiled_together(ppo_both_replays):
    records, err = ppo_both_replays
    assert [(r["stage"], r["replay"]) for r in records] == [("ppo", "parallel"), ("ppo", "scan")]
    parallel, scan = records
    # the two replays are different programs, each compiled once, one after the other
    assert parallel["stablehlo_lines"] != scan["stablehlo_lines"]
    assert err.count("compiled in") == 2 and "compiling 2 update(s) one after another" in err  # CPU: serially
    assert scan["compiled_together_ready_s"] >= parallel["compiled_together_ready_s"] + scan["compile_s"]
    # the model's FLOPs count the arithmetic, the same for either replay
    assert parallel["model_gflop_per_env_step"] == scan["model_gflop_per_env_step"] > 0


def test_bc_flop_model_counts_the_expert_render_and_the_rematerialised_replay():
    gflop = dict(render=1.0, f_loc=10.0, f_vis_forward=100.0, f_vis_grad=1000.0, agent_forward=1e4, agent_grad=1e5)
    expert, replay = 1 + 10, 1 + 1000 + 1e5
    rematerialised = 1 + 100 + 1e4
    assert bench_train.bc_gflop_per_env_step(gflop) == expert + replay + rematerialised
    # a frozen F_vis (vis_lr_scale 0): its forward once, no backward
    assert bench_train.bc_gflop_per_env_step(gflop, train_vis=False) == expert + (1 + 100 + 1e5) + (1 + 1e4)


def test_bench_train_refuses_a_parallel_replay_where_it_is_not_exact(capsys):
    assert bench_train.main(["--config", "configs/quick.yaml", "--replay", "parallel", "agent.ltm=recurrent"]) == 2
    assert "scan replay" in capsys.readouterr().err


def test_ppo_flop_model_adds_the_rollout_and_each_epochs_replay():
    gflop = dict(render=1.0, f_loc=10.0, f_vis_forward=100.0, f_vis_grad=1000.0,
                 agent_forward=1e4, agent_grad=1e5)
    rollout, replay = 1 + 10 + 100 + 1e4, 1 + 1000 + 1e5
    assert bench_pieces.ppo_gflop_per_env_step(gflop, epochs=2, remat=False) == rollout + 2 * replay
    assert bench_pieces.ppo_gflop_per_env_step(gflop, epochs=3, remat=True) == rollout + 3 * (replay + 100 + 1e4)
    frozen_replay = 1 + 100 + 1e5 + 1e4  # render, F_vis forward, agent step with gradient, its rematerialised forward
    assert bench_pieces.ppo_gflop_per_env_step(gflop, epochs=2, remat=True, train_vis=False) == rollout + 2 * frozen_replay


def test_bench_train_refuses_bad_input_with_a_message(capsys):
    assert bench_train.main(["--config", "configs/quick.yaml", "ppo.no_such_key=1"]) == 2
    assert "no_such_key" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench_train.main(["--config", "configs/quick.yaml", "--pool-size", "0"])
    assert "--pool-size must be >= 1" in capsys.readouterr().err


@pytest.mark.slow
def test_lower_only_sizes_each_program_without_compiling_it(capsys):
    # bc and dagger, the stages `ppo_both_replays` does not run: each stage's update goes through one test here
    records, err = _bench_all(capsys, "--stage", "bc", "dagger", "--lower-only")
    assert [(r["stage"], r["replay"]) for r in records] == [("bc", "parallel"), ("dagger", "parallel")]  # auto
    assert [r["env_steps_per_update"] for r in records] == [4 * 6, 4 * 5]  # TINY: bc 4 envs × 6 steps, dagger 4 × 5
    assert all(r["stablehlo_lines"] > 1000 and r["lower_s"] > 0 for r in records)
    assert "compil" not in err and "env-steps/s" not in err


@pytest.mark.slow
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
    records, err = _bench_all(capsys, "--stage", "bc", "dagger", "--replay", "parallel", "scan", "--no-flops",
                              "--one-at-a-time")
    names = [name for _, name in calls[::2]]  # every case of --stage × --replay, stage by stage
    assert names == ["bc (parallel replay)", "bc (scan replay)", "dagger (parallel replay)", "dagger (scan replay)"]
    assert calls == [(step, name) for name in names for step in ("compile", "time")]
    assert [r["stage"] for r in records] == ["bc", "bc", "dagger", "dagger"]
    assert "model FLOPs" not in err and all(r["model_gflop_per_env_step"] is None for r in records)  # --no-flops
