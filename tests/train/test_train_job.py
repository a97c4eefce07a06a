"""The training job: stages, resume equality, NaN stop, checkpoint errors, the CLI."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from memonav_jax.checkpoint import Checkpointer, CheckpointError
from memonav_jax.train import job as job_lib
from memonav_jax.train.__main__ import main as train_main
from memonav_jax.train.ahead import CompiledOrJitted
from tests.helpers import TINY, assert_finite_tree, assert_trees_equal, tiny_config

STAGES = "run.stages=[bc,ppo]"


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("full")
    variables, loc = job_lib.run(tiny_config(STAGES), run_dir, tensorboard=False)
    return run_dir, variables, loc


@pytest.mark.slow
@pytest.mark.ci
def test_job_writes_metrics_checkpoints_and_config(uninterrupted):
    run_dir, variables, _ = uninterrupted
    assert_finite_tree(variables)
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    keys = set().union(*lines)
    assert {"bc/action_ce", "train/success", "train/policy", "ppo/sps", "bc/sps"} <= keys
    assert [x["step"] for x in lines] == [1, 2, 3, 4]
    for stage, first in (("bc", 0), ("ppo", 2)):  # each stage's first logged update carries its start-up times
        assert lines[first][f"{stage}/first_update_s"] > 0 and lines[first][f"{stage}/pool_build_s"] > 0
        assert f"{stage}/first_update_s" not in lines[first + 1]
    assert (run_dir / "config.yaml").is_file()
    assert Checkpointer(run_dir / "checkpoints").latest_step() == 4


@pytest.mark.slow
@pytest.mark.ci
def test_each_stage_validates_at_its_end_unless_eval_every_is_zero(uninterrupted, tmp_path):
    run_dir, _, _ = uninterrupted
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if "eval/success" in x] == [2, 4]  # the last BC and PPO updates
    job_lib.run(tiny_config("run.stages=[bc]", "eval.every=0"), tmp_path, tensorboard=False)
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert lines and not any("eval/success" in x for x in lines)


def untimed(run_dir):
    """metrics.jsonl without the wall-clock figures."""
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in x.items() if not k.endswith(("_s", "/sps"))} for x in lines]


@pytest.mark.slow
@pytest.mark.ci
def test_compiling_stages_ahead_changes_no_number(uninterrupted, tmp_path):
    run_dir, variables, _ = uninterrupted  # compiled its stages ahead (run.compile_ahead's default)
    plain, _ = job_lib.run(tiny_config(STAGES, "run.compile_ahead=false"), tmp_path, tensorboard=False)
    assert_trees_equal(plain, variables)
    assert untimed(tmp_path) == untimed(run_dir)


@pytest.mark.slow
@pytest.mark.ci
def test_each_stage_runs_the_update_compiled_for_it_ahead(tmp_path, monkeypatch, capfd):
    taken, take = {}, job_lib.AheadCompiler.take

    def spy(self, name, jitted):
        taken[name] = take(self, name, jitted)
        return taken[name]

    monkeypatch.setattr(job_lib.AheadCompiler, "take", spy)
    job_lib.run(tiny_config(STAGES, "bc.updates=1", "ppo.updates=1"), tmp_path, tensorboard=False)
    assert set(taken) == {"bc/update", "bc/probe", "ppo/update"}
    assert all(isinstance(p, CompiledOrJitted) and p.uses_compiled for p in taken.values())
    err = capfd.readouterr().err
    assert "compiling it again" not in err and "ahead failed" not in err


@pytest.mark.slow
def test_resume_gives_identical_parameters(uninterrupted, tmp_path):
    _, variables, _ = uninterrupted
    cfg = tiny_config(STAGES)
    assert job_lib.run(cfg, tmp_path, tensorboard=False, stop_after=3) is None  # stops inside PPO
    assert Checkpointer(tmp_path / "checkpoints").read_meta()["stage"] == "ppo"
    resumed, _ = job_lib.run(cfg, tmp_path, resume=True, tensorboard=False)
    assert_trees_equal(resumed, variables)


@pytest.mark.slow
def test_resume_logs_each_step_once(tmp_path):
    cfg = tiny_config(STAGES, "run.checkpoint_every=2")
    assert job_lib.run(cfg, tmp_path, tensorboard=False, stop_after=3) is None  # step 3 logged, not saved
    assert Checkpointer(tmp_path / "checkpoints").latest_step() == 2
    job_lib.run(cfg, tmp_path, resume=True, tensorboard=False)
    steps = [json.loads(x)["step"] for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]


@pytest.mark.slow
@pytest.mark.ci
def test_resume_with_another_config_is_refused(uninterrupted):
    run_dir, _, _ = uninterrupted
    with pytest.raises(CheckpointError, match="another config"):
        job_lib.Job(tiny_config(STAGES, "ppo.lr=1e-3"), run_dir, resume=True, tensorboard=False)


@pytest.mark.slow
def test_time_limit_checkpoints_and_stops_then_resume_is_identical(uninterrupted, tmp_path):
    _, variables, _ = uninterrupted
    assert job_lib.run(tiny_config(STAGES, "run.time_limit_s=1e-6", "run.checkpoint_every=100"), tmp_path, tensorboard=False) is None
    meta = Checkpointer(tmp_path / "checkpoints").read_meta()
    assert (meta["stage"], meta["stage_update"]) == ("bc", 1)  # saved at once, off the checkpoint cadence
    resumed, _ = job_lib.run(tiny_config(STAGES), tmp_path, resume=True, tensorboard=False)
    assert_trees_equal(resumed, variables)


@pytest.mark.slow
def test_resume_may_lengthen_the_current_and_later_stages(tmp_path):
    cfg = tiny_config(STAGES)
    assert job_lib.run(cfg, tmp_path, tensorboard=False, stop_after=1) is None  # stops inside BC
    longer = tiny_config(STAGES, f"bc.updates={cfg.bc.updates + 1}", f"ppo.updates={cfg.ppo.updates + 1}")
    job_lib.run(longer, tmp_path, resume=True, tensorboard=False)
    meta = Checkpointer(tmp_path / "checkpoints").read_meta()
    assert (meta["stage"], meta["stage_update"], meta["completed"]) == ("ppo", cfg.ppo.updates + 1, True)


@pytest.mark.slow
@pytest.mark.ci
def test_resume_may_not_change_a_finished_stage_or_go_below_the_checkpoint(uninterrupted):
    run_dir, _, _ = uninterrupted  # its latest checkpoint is PPO's last update
    cfg = tiny_config(STAGES)
    with pytest.raises(CheckpointError, match="bc.updates differ"):
        job_lib.Job(tiny_config(STAGES, f"bc.updates={cfg.bc.updates + 1}"), run_dir, resume=True, tensorboard=False)
    with pytest.raises(CheckpointError, match="past the"):
        job_lib.Job(tiny_config(STAGES, f"ppo.updates={cfg.ppo.updates - 1}"), run_dir, resume=True, tensorboard=False)


@pytest.mark.slow
@pytest.mark.ci
def test_a_fresh_run_never_overwrites_an_existing_run(uninterrupted):
    run_dir, _, _ = uninterrupted
    with pytest.raises(CheckpointError, match="already holds checkpoints"):
        job_lib.Job(tiny_config(STAGES), run_dir, tensorboard=False)


@pytest.mark.slow
def test_cli_stops_at_its_time_limit_and_resumes_with_the_runs_own_config(tmp_path, capsys):
    tiny = [f"--run-dir={tmp_path}", "--no-tensorboard", "--config", "configs/quick.yaml", *TINY, "run.stages=[bc]"]
    assert train_main(tiny + ["run.time_limit_s=1e-6"]) == 0
    assert "stopped at run.time_limit_s" in capsys.readouterr().out
    assert train_main([f"--run-dir={tmp_path}", "--no-tensorboard", "--resume", "run.time_limit_s=0"]) == 0
    assert "done:" in capsys.readouterr().out
    meta = Checkpointer(tmp_path / "checkpoints").read_meta()
    assert meta["completed"] and meta["stage"] == "bc"


def test_resume_without_checkpoint_is_a_clear_cli_error(tmp_path, capsys):
    code = train_main(["--config", "configs/quick.yaml", "--run-dir", str(tmp_path), "--resume", "--no-tensorboard"])
    assert code == 2
    assert "holds no checkpoint" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.ci
def test_corrupted_checkpoint_is_a_clear_error(uninterrupted, tmp_path):
    import shutil

    run_dir, _, _ = uninterrupted
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    latest = copy / "checkpoints" / "4"
    for f in (latest / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"garbage")
    (latest / "meta" / "metadata").write_text("{not json")
    with pytest.raises(CheckpointError, match="partial or corrupted"):
        Checkpointer(copy / "checkpoints").read_meta()
    shutil.rmtree(latest / "meta")
    with pytest.raises(CheckpointError):
        job_lib.Job(tiny_config(STAGES), copy, resume=True, tensorboard=False)


def test_bad_override_is_refused_before_compiling(tmp_path, capsys):
    assert train_main(["--run-dir", str(tmp_path), "ppo.lrr=1"]) == 2
    assert "did you mean 'ppo.lr'" in capsys.readouterr().err
    assert train_main(["--run-dir", str(tmp_path), "ppo.num_envs=-3"]) == 2
    for bad, says in (("eval.every=-1", "eval.every must be >= 0"), ("run.time_limit_s=-5", "run.time_limit_s must be >= 0")):
        capsys.readouterr()
        assert train_main(["--run-dir", str(tmp_path), bad]) == 2
        assert says in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.ci
def test_nan_stops_training_and_keeps_the_last_good_checkpoint(tmp_path):
    cfg = tiny_config("run.stages=[bc]", "bc.updates=3", "bc.lr=1e38", "bc.max_grad_norm=1e38")
    with pytest.raises(job_lib.TrainingDiverged, match="last good checkpoint"):
        job_lib.run(cfg, tmp_path, tensorboard=False)
    ckpt = Checkpointer(tmp_path / "checkpoints")
    policy, _, _ = ckpt.restore_policy()
    assert_finite_tree(policy["variables"])


@pytest.mark.slow
@pytest.mark.ci
def test_pretrain_stage_reports_recall(tmp_path):
    job_lib.run(tiny_config("run.stages=[pretrain]"), tmp_path, tensorboard=False)
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert 0.0 <= lines[-1]["pretrain/val_recall_at_1"] <= 1.0
    assert jax.tree_util.tree_leaves(lines)


def test_pool_rounds_prefetch_the_next_round_and_return_each_round_as_built():
    built = []

    def build(round_index):
        built.append(round_index)
        return {"round": jax.numpy.asarray(round_index)}

    pools = job_lib.PoolRounds(build, last_round=2, ready={0: {"round": jax.numpy.asarray(0)}})
    try:
        assert int(pools.get(0)["round"]) == 0  # given ready, not built
        assert int(pools.get(1)["round"]) == 1  # was built in the background after round 0
        assert int(pools.get(2)["round"]) == 2
    finally:
        pools.close()
    assert built == [1, 2]  # each missing round once, none past the last


@pytest.mark.parametrize("augment", [True, False])
def test_ppo_pool_goal_panoramas_are_column_rolled_per_goal_when_asked(tmp_path, augment):
    """`ppo.goal_yaw_augment` rolls each (episode, goal) panorama of the PPO pool by its own column shift."""
    job = job_lib.Job(tiny_config("run.stages=[ppo]", f"ppo.goal_yaw_augment={str(augment).lower()}"), tmp_path,
                      tensorboard=False, quiet=True)
    cfg = job.cfg
    plain = job.params_for(0, job_lib.POOL_PURPOSE["ppo"], job.train_bank, cfg.pool.kind, cfg.pool.size)
    pool = job.stage_pool("ppo", 0)
    base_rgb, base_depth = np.asarray(plain.goal_rgb), np.asarray(plain.goal_depth)
    rgb, depth = np.asarray(pool.goal_rgb), np.asarray(pool.goal_depth)
    np.testing.assert_array_equal(np.asarray(pool.pool.goals), np.asarray(plain.pool.goals))  # the same episodes
    if not augment:
        np.testing.assert_array_equal(rgb, base_rgb)
        np.testing.assert_array_equal(depth, base_depth)
        return
    num_episodes, max_goals, _, width = base_rgb.shape[:4]
    shifts = np.zeros((num_episodes, max_goals), int)
    for p in range(num_episodes):
        for k in range(max_goals):
            matching = [s for s in range(width) if np.array_equal(np.roll(base_rgb[p, k], s, axis=1), rgb[p, k])
                        and np.array_equal(np.roll(base_depth[p, k], s, axis=1), depth[p, k])]
            assert matching, f"episode {p} goal {k}: the goal panorama is not a column roll of the plain one"
            shifts[p, k] = matching[0]
    assert not np.array_equal(rgb, base_rgb)
    assert len(np.unique(shifts)) > 1  # each goal its own shift, not one roll for the pool
