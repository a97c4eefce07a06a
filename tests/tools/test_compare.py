"""tools/compare.py: what it runs, what it skips on a second call, the table it assembles."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import TINY

from memonav_jax import configlib
from memonav_jax.config import load_config
from tools import compare


def fake_summary(value: float) -> dict:
    keys = ("sr", "spl", "pr", "ppl")
    return {**{k: value for k in keys}, **{k + "_lo": value - 0.01 for k in keys},
            **{k + "_hi": value + 0.01 for k in keys}}


class FakeRunner:
    """Stands in for the train / evaluate subprocesses and records what was asked of it."""

    def __init__(self, train_status: int = 0, stops_early: int = 0):
        self.commands: list[list[str]] = []
        self.train_status = train_status
        self.stops_early = stops_early  # this many training calls end at run.time_limit_s

    def finished(self, run_dir: Path) -> bool:
        trained = sum(c[2] == "memonav_jax.train" and str(run_dir) in c for c in self.commands)
        return trained > self.stops_early

    def __call__(self, command: list[str]) -> int:
        self.commands.append(command)
        if command[2] == "memonav_jax.train":
            run_dir = Path(command[command.index("--run-dir") + 1])
            (run_dir / "checkpoints" / "1").mkdir(parents=True, exist_ok=True)
            overrides = [c for c in command[command.index("--run-dir") + 2:] if "=" in c]
            configlib.save_yaml(load_config(command[command.index("--config") + 1], overrides), run_dir / "config.yaml")
            return self.train_status
        dataset = Path(command[command.index("--episodes") + 1]).stem
        out = Path(command[command.index("--out") + 1])
        run_dir = Path(command[command.index("--checkpoint") + 1])
        forget = float(command[command.index("--forget") + 1])
        evaluated = ["env.motion.noise=true", f"agent.forgetting={str(forget > 0).lower()}"]
        evaluated += [f"agent.forget_fraction={forget}"] if forget > 0 else []
        config = configlib.to_dict(load_config(str(run_dir / "config.yaml"), evaluated))
        value = 0.5 if "vgm" in str(run_dir) else 0.7
        out.write_text(json.dumps({"config": config, "datasets": {dataset: {"summary": fake_summary(value)}}}))
        return 0

    def kinds(self) -> list[str]:
        return [c[2] for c in self.commands]


def run(exp: compare.Experiment, models, datasets, runner: FakeRunner) -> str:
    return compare.run(exp, models, datasets, runner, finished=runner.finished)


def experiment(tmp_path) -> compare.Experiment:
    return compare.Experiment(config="configs/quick.yaml", out=tmp_path / "cmp", overrides=("bc.updates=3",))


def test_runs_what_is_missing_and_nothing_twice(tmp_path):
    exp, runner = experiment(tmp_path), FakeRunner()
    run(exp, ["memonav", "vgm"], ["test_1goal_hard", "test_2goal"], runner)
    assert runner.kinds() == ["memonav_jax.train"] + ["memonav_jax.evaluate"] * 2 + \
        ["memonav_jax.train"] + ["memonav_jax.evaluate"] * 2
    train = runner.commands[0]
    assert "agent.variant=memonav" in train and "bc.updates=3" in train and "--resume" not in train
    record = json.loads(exp.result_path("vgm", "test_2goal").read_text())
    cfg = load_config(str(exp.run_dir("vgm") / "config.yaml"))
    assert cfg.agent.variant == "vgm" and cfg.bc.updates == 3
    assert record["training"]["env_steps"] == cfg.bc.num_envs * cfg.bc.clip_len * cfg.bc.updates + \
        cfg.ppo.num_envs * cfg.ppo.rollout_len * cfg.ppo.updates + \
        (cfg.dagger.num_envs * cfg.dagger.rollout_len * cfg.dagger.updates if "dagger" in cfg.run.stages else 0)

    again = FakeRunner()
    run(exp, ["memonav", "vgm"], ["test_1goal_hard", "test_2goal"], again)
    assert again.commands == []
    exp.result_path("vgm", "test_2goal").unlink()
    run(exp, ["memonav", "vgm"], ["test_1goal_hard", "test_2goal"], again)
    assert again.kinds() == ["memonav_jax.evaluate"]


def test_the_env_step_budget_counts_daggers_rehearsal_streams(tmp_path):
    exp = compare.Experiment(config="configs/quick.yaml", out=tmp_path / "cmp",
                             overrides=("run.stages=[bc,dagger,ppo]", "bc.updates=3", "dagger.updates=2",
                                        "dagger.num_envs=4", "dagger.rollout_len=8", "dagger.rehearsal_envs=2"))
    run(exp, ["memonav"], ["test_1goal_hard"], FakeRunner())
    cfg = load_config(str(exp.run_dir("memonav") / "config.yaml"))
    by_hand = (cfg.bc.num_envs * cfg.bc.clip_len * 3 + (4 + 2) * 8 * 2
               + cfg.ppo.num_envs * cfg.ppo.rollout_len * cfg.ppo.updates)
    record = json.loads(exp.result_path("memonav", "test_1goal_hard").read_text())
    assert record["training"]["env_steps"] == by_hand


def test_an_unfinished_run_is_resumed_and_an_empty_checkpoint_folder_starts_afresh(tmp_path):
    exp = experiment(tmp_path)
    (exp.run_dir("vgm") / "checkpoints").mkdir(parents=True)  # a first start that failed before saving
    (exp.run_dir("memonav") / "checkpoints" / "50").mkdir(parents=True)
    runner = FakeRunner()
    run(exp, ["vgm", "memonav"], ["test_1goal_hard"], runner)
    assert "--resume" not in runner.commands[0] and "--resume" in runner.commands[2]


def test_a_training_stopped_by_its_time_limit_is_resumed_and_only_then_evaluated(tmp_path, capsys):
    exp = compare.Experiment(config="configs/quick.yaml", out=tmp_path / "cmp",
                             overrides=("bc.updates=3", "run.time_limit_s=60"))
    runner = FakeRunner(stops_early=1)
    run(exp, ["vgm"], ["test_1goal_hard"], runner)
    assert runner.kinds() == ["memonav_jax.train"]
    assert "training stopped before its end" in capsys.readouterr().out
    assert not (exp.run_dir("vgm") / "done.json").exists() and not exp.result_path("vgm", "test_1goal_hard").exists()
    run(exp, ["vgm"], ["test_1goal_hard"], runner)
    assert runner.kinds() == ["memonav_jax.train"] * 2 + ["memonav_jax.evaluate"]
    assert "--resume" in runner.commands[1]
    walls = json.loads((exp.run_dir("vgm") / "train_wall_s.json").read_text())["train_wall_s"]
    record = json.loads((exp.run_dir("vgm") / "done.json").read_text())
    assert record["train_wall_s"] == round(walls, 1)
    assert record["recipe_overrides"] == ["bc.updates=3"]  # the time limit is bookkeeping, not the recipe


def test_a_run_of_another_recipe_is_refused_and_kept(tmp_path, capsys):
    from memonav_jax.cli import ErrorExit

    exp = experiment(tmp_path)
    run(exp, ["vgm"], ["test_1goal_hard"], FakeRunner())
    longer = compare.Experiment(config=exp.config, out=exp.out, overrides=("bc.updates=4", "run.time_limit_s=60"))
    runner = FakeRunner()
    with pytest.raises(ErrorExit) as info:
        run(longer, ["vgm"], ["test_1goal_hard"], runner)
    assert info.value.code == 2 and runner.commands == []
    assert "trained with another recipe (bc.updates differ" in capsys.readouterr().err
    assert exp.result_path("vgm", "test_1goal_hard").exists()
    same = compare.Experiment(config=exp.config, out=exp.out, overrides=("bc.updates=3", "run.time_limit_s=60"))
    run(same, ["vgm"], ["test_1goal_hard"], runner)  # a bookkeeping key is not the recipe
    assert runner.commands == []


def test_later_models_start_from_the_first_runs_encoders_unless_told_not_to(tmp_path):
    class WritesEncoders(FakeRunner):
        def __call__(self, command):
            status = super().__call__(command)
            if command[2] == "memonav_jax.train":
                (Path(command[command.index("--run-dir") + 1]) / compare.ENCODERS_FILE).write_bytes(b"x")
            return status

    exp, runner = experiment(tmp_path), WritesEncoders()
    run(exp, ["memonav", "vgm"], ["test_1goal_hard"], runner)
    first, second = (c for c in runner.commands if c[2] == "memonav_jax.train")
    assert not any(c.startswith("run.encoders_from=") for c in first)
    assert f"run.encoders_from={exp.run_dir('memonav')}" in second
    assert json.loads((exp.run_dir("vgm") / "done.json").read_text())["recipe_overrides"] == ["bc.updates=3"]

    alone = compare.Experiment(config=exp.config, out=tmp_path / "alone", overrides=exp.overrides,
                               share_encoders=False)
    runner = WritesEncoders()
    run(alone, ["memonav", "vgm"], ["test_1goal_hard"], runner)
    assert not any(c.startswith("run.encoders_from=") for command in runner.commands for c in command)


def test_a_failed_training_stops_with_its_status_and_writes_no_result(tmp_path, capsys):
    from memonav_jax.cli import ErrorExit

    exp = experiment(tmp_path)
    with pytest.raises(ErrorExit) as info:
        run(exp, ["vgm"], ["test_1goal_hard"], FakeRunner(train_status=3))
    assert info.value.code == 3
    assert "training vgm failed" in capsys.readouterr().err
    assert not exp.result_path("vgm", "test_1goal_hard").exists()
    assert not (exp.run_dir("vgm") / "done.json").exists()


def test_table_has_one_row_per_model_with_intervals(tmp_path):
    exp = experiment(tmp_path)
    run(exp, ["memonav", "vgm"], ["test_1goal_hard", "test_4goal"], FakeRunner())
    text = (exp.out / "table.md").read_text()
    lines = text.strip().split("\n\n")[0].splitlines()  # the main table, before the sections under it
    assert len(lines) == 4 and lines[2].startswith("| memonav |") and lines[3].startswith("| vgm |")
    assert "70.0 [69.0, 71.0]" in lines[2] and "50.0 [49.0, 51.0]" in lines[3]
    assert lines[2].count("—") == 4  # 2- and 3-goal not evaluated



def test_what_stop_reads_is_tabled_under_the_results_that_hold_it(tmp_path):
    exp = experiment(tmp_path)
    run(exp, ["memonav", "vgm"], ["test_1goal_hard", "test_4goal"], FakeRunner())
    path = exp.result_path("vgm", "test_4goal")
    result = json.loads(path.read_text())
    buckets = ("lt_0.5m", "0.5_1m", "1_2m", "gt_2m")
    result["datasets"]["test_4goal"]["summary"].update(
        {"stop/precision": 0.25, "stop/recall": 0.75, "stop/distance_mean": 3.0, "stop/distance_p5": 0.5,
         "stop/distance_p50": 2.5, "stop/distance_p95": 9.0,
         **{f"stop/p_stop_{b}": p for b, p in zip(buckets, (0.3, 0.2, 0.1, 0.012))},
         **{f"stop/freq_{b}": p for b, p in zip(buckets, (0.3, 0.2, 0.1, 0.01))},
         **{f"stop/closeness_{b}": p for b, p in zip(buckets, (0.8, 0.6, 0.3, None))}})
    path.write_text(json.dumps(result))
    lines = compare.table(exp).strip().splitlines()
    at = lines.index("What STOP reads in each result:")
    rows = [x for x in lines[at + 2:] if x.startswith("| ") and "---" not in x][1:]
    assert rows == ["| vgm, test_4goal | 0.250 | 0.750 | 0.300 / 0.200 / 0.100 / 0.012 | 0.300 / 0.200 / 0.100 / "
                    "0.010 | 3.000 (0.500 / 2.500 / 9.000) | 0.800 / 0.600 / 0.300 / – |"]

def test_the_table_leaves_out_results_of_another_recipe(tmp_path):
    exp = experiment(tmp_path)
    run(exp, ["memonav", "vgm"], ["test_1goal_hard"], FakeRunner())
    path = exp.result_path("vgm", "test_1goal_hard")
    result = json.loads(path.read_text())
    result["config"]["bc"]["updates"] = 4
    path.write_text(json.dumps(result))
    text = compare.table(exp)
    assert "| memonav |" in text and "| vgm |" not in text
    assert "Left out: vgm (trained by another recipe: bc.updates)." in text


def test_the_table_reports_result_files_it_cannot_use_instead_of_failing(tmp_path):
    exp = experiment(tmp_path)
    run(exp, ["memonav", "vgm", "cnnlstm"], ["test_1goal_hard"], FakeRunner())
    by_hand = exp.result_path("vgm", "test_1goal_hard")  # an evaluate JSON copied in: no training record
    result = json.loads(by_hand.read_text())
    del result["training"]
    by_hand.write_text(json.dumps(result))
    exp.result_path("cnnlstm", "test_1goal_hard").write_text('{"datasets": ')  # cut off mid-write
    text = compare.table(exp)
    assert "| memonav |" in text and "| vgm |" not in text and "| cnnlstm |" not in text
    assert "vgm (vgm__test_1goal_hard.json has no training record, so it was not written by tools/compare" in text
    assert "cnnlstm (cnnlstm__test_1goal_hard.json is not a JSON file: delete it" in text


def test_models_without_the_forgetting_module_are_tested_without_forgetting(tmp_path):
    exp = experiment(tmp_path)
    forget = {m: exp.evaluate_command(m, "test_2goal", tmp_path / "x.json") for m in compare.MODELS}
    forget = {m: c[c.index("--forget") + 1] for m, c in forget.items()}
    assert forget == {"memonav": "0.2", "vgm": "0.0", "cnnlstm": "0.0", "memonav_no_forgetting": "0.0",
                      "memonav_no_ltm": "0.2", "memonav_gcn": "0.2", "vgm_forgetting": "0.2",
                      "memonav_gcn_no_forgetting": "0.0", "memonav_goal_match": "0.2"}


def test_the_no_forgetting_ablation_is_memonavs_run_tested_without_forgetting(tmp_path, capsys):
    exp, runner = experiment(tmp_path), FakeRunner()
    assert {m: exp.trained_as(m) for m in compare.MODELS} == {
        **{m: m for m in compare.MODELS}, "memonav_no_forgetting": "memonav", "vgm_forgetting": "vgm",
        "memonav_gcn_no_forgetting": "memonav_gcn"}
    run(exp, ["memonav_no_forgetting", "memonav"], ["test_2goal"], runner)
    assert runner.kinds() == ["memonav_jax.train"] + ["memonav_jax.evaluate"] * 2
    train = runner.commands[0]
    assert train[train.index("--run-dir") + 1] == str(exp.out / "runs" / "memonav")
    assert "agent.forgetting=false" not in train
    evals = runner.commands[1:]
    assert {c[c.index("--checkpoint") + 1] for c in evals} == {str(exp.out / "runs" / "memonav")}
    assert [c[c.index("--forget") + 1] for c in evals] == ["0.0", "0.2"]
    assert not (exp.out / "runs" / "memonav_no_forgetting").exists()
    assert "memonav_no_forgetting: tested from memonav's run" in capsys.readouterr().out
    text = compare.table(exp)
    assert "| memonav | " in text and "| memonav_no_forgetting | " in text
    assert "Shared runs: memonav_no_forgetting is memonav's run tested with agent.forgetting=false." in text


def test_table_2_orders_the_map_models_by_their_components_from_three_trainings(tmp_path):
    exp, runner = experiment(tmp_path), FakeRunner()
    models = ["memonav", "memonav_gcn_no_forgetting", "vgm_forgetting", "memonav_no_forgetting", "vgm",
              "memonav_gcn", "cnnlstm"]
    run(exp, models, ["test_1goal_hard"], runner)
    trained = [c[c.index("--run-dir") + 1] for c in runner.commands if c[2] == "memonav_jax.train"]
    assert [Path(t).name for t in trained] == ["memonav", "memonav_gcn", "vgm", "cnnlstm"]
    section = compare.table(exp).split("The paper's Table 2 layout (its components in each model):")[1]
    rows = [line for line in section.strip().splitlines() if line.startswith("| ")][1:]  # the header dropped
    assert [[c.strip() for c in r.strip("|").split("|")][:4] for r in rows] == [
        ["", "", "", "vgm"], ["✓", "", "", "vgm_forgetting"], ["", "✓", "", "memonav_gcn_no_forgetting"],
        ["✓", "✓", "", "memonav_gcn"], ["", "✓", "✓", "memonav_no_forgetting"], ["✓", "✓", "✓", "memonav"]]
    assert rows[0].endswith("| 50.0 [49.0, 51.0] | — | — | — |")  # the fake VGM's SR; no multi-goal set run


def test_a_setting_moved_from_an_override_into_the_config_file_is_the_same_recipe(tmp_path):
    exp = experiment(tmp_path)
    run(exp, ["memonav"], ["test_1goal_hard"], FakeRunner())
    folded = tmp_path / "folded.yaml"
    folded.write_text(f"base: {Path('configs/quick.yaml').resolve()}\nbc: {{updates: 3}}\n")
    same = compare.Experiment(config=str(folded), out=exp.out)
    assert "| memonav |" in compare.table(same) and "Left out" not in compare.table(same)
    moved = compare.Experiment(config="configs/quick.yaml", out=exp.out)  # bc.updates back to quick's default
    assert "Left out: memonav (trained by another recipe: bc.updates)." in compare.table(moved)


@pytest.mark.parametrize("argv, message", [
    (["--models", "memonav,alexnet"], "unknown ['alexnet']"),
    (["--datasets", "test_9goal"], "no file data/episodes/test_9goal.json"),
    (["--forget", "1.5"], "--forget must be in [0, 1)"),
    (["--config", "configs/none.yaml"], "no file configs/none.yaml"),
])
def test_bad_arguments_are_refused(argv, message, capsys):
    with pytest.raises(SystemExit) as info:
        compare.main(["--out", "x", *argv])
    assert info.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_quick_smoke_trains_and_evaluates_one_model(tmp_path):
    """The real subprocesses on the tiniest config: one model, one BC update and no validation during
    training, one dataset, two episodes."""
    out = tmp_path / "cmp"
    status = compare.main(["--config", "configs/quick.yaml", "--out", str(out), "--models", "vgm",
                           "--datasets", "test_1goal_hard", "--limit", "2", *TINY, "run.stages=[bc]", "bc.updates=1",
                           "eval.every=0"])
    assert status == 0, "compare failed"
    result = json.loads((out / "vgm__test_1goal_hard.json").read_text())
    assert result["datasets"]["test_1goal_hard"]["summary"]["episodes"] == 2
    assert result["training"]["env_steps"] > 0
    table = (out / "table.md").read_text()
    assert "| vgm |" in table and "| vgm, test_1goal_hard | " in table  # with what STOP reads
