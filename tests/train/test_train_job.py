"""The training job: stages, resume equality (after a SIGKILL too), NaN stop, checkpoint errors, the CLI.

Compiling rules this file's wall time (each update program is 30-90 s of XLA on 2 CPU cores, and
even a persistent-cache hit re-traces and lowers it, ~20 s), so jobs are few and alike: all but the
pretrain one run TINY with the same compiled programs (`tiny_job`, varying only stage lengths and
`job.BOOKKEEPING_KEYS`), and two module fixtures serve most tests: `uninterrupted`, one run start
to end without compiling ahead, and `resumed`, the same run stopped three ways and resumed each
time, compiling ahead (a resumed jitted update takes committed arrays and would compile anew).
"""

from __future__ import annotations

import builtins
import contextlib
import json
import shutil
import signal
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.checkpoint import Checkpointer, CheckpointError
from memonav_jax.train import __main__ as train_cli
from memonav_jax.train import ahead as ahead_lib
from memonav_jax.train import job as job_lib
from memonav_jax.train.__main__ import main as train_main
from memonav_jax.train.ahead import CompiledOrJitted
from tests.helpers import (
    TINY,
    assert_finite_tree,
    assert_trees_equal,
    latest_checkpoint,
    start_training,
    tiny_config,
    wait_for,
)

STAGES = "run.stages=[bc,ppo]"
# `resumed` stops inside BC and lengthens it (BC >= 3); in PPO it stops after an update not saved (its 3rd, after a
# checkpoint at its 2nd), then at its 3rd again, leaving the CLI 2 updates to show that the time limit was lifted
BC_UPDATES, PPO_UPDATES = 3, 5
LAST = BC_UPDATES + PPO_UPDATES
PLAIN = "run.compile_ahead=false"


def tiny_job(*overrides: str):
    """The config of every job here but the pretrain one: the same programs, whatever these overrides."""
    return tiny_config(STAGES, f"bc.updates={BC_UPDATES}", f"ppo.updates={PPO_UPDATES}", *overrides)


def checkpoints(run_dir) -> Checkpointer:
    """A new reader of the run's checkpoints (one made earlier does not see later steps)."""
    return Checkpointer(run_dir / "checkpoints")


def records(run_dir):
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def untimed(run_dir):
    """metrics.jsonl without the wall-clock figures."""
    return [{k: v for k, v in x.items() if not k.endswith(("_s", "/sps"))} for x in records(run_dir)]


@contextlib.contextmanager
def recorded(module, name: str):
    """Records the messages `module.<name>` (a print-like function) is called with, and calls it.
    Module fixtures cannot take capsys, and a redirected sys.stdout does not survive pytest's
    capture being suspended and resumed (as live logging does)."""
    said, passed = [], getattr(module, name, builtins.print)

    def record(*args, **kwargs):
        said.append(" ".join(map(str, args)))
        return passed(*args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(module, name, record, raising=False)
        yield said


@contextlib.contextmanager
def ahead_takes():
    """Records, per `begin()`, the programs the stages take from `job.AheadCompiler`."""
    parts, take = [], job_lib.AheadCompiler.take

    def spy(self, name, jitted):
        parts[-1][name] = take(self, name, jitted)
        return parts[-1][name]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(job_lib.AheadCompiler, "take", spy)
        yield SimpleNamespace(parts=parts, begin=lambda: parts.append({}))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """A BC + PPO run start to end, its updates jitted in the stages (run.compile_ahead=false)."""
    run_dir = tmp_path_factory.mktemp("full")
    with ahead_takes() as takes:
        takes.begin()
        variables, loc = job_lib.run(tiny_job(PLAIN), run_dir, tensorboard=False)
    return SimpleNamespace(run_dir=run_dir, variables=variables, loc=loc, taken=takes.parts[0])


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """`uninterrupted`'s run stopped and resumed in four parts, taking its updates compiled ahead
    (but for part 1's, jitted: a fresh start compiles the same programs either way):
    1. the CLI starts it shorter (BC 2, PPO 4 updates) with a time limit and run.checkpoint_every=100:
       it stops after BC's first update;
    2. resumed with the full lengths and run.checkpoint_every=2, preempted (stop_after) after 5 updates:
       the last checkpoint is PPO's 2nd update (step 5), its 3rd (step 6) is logged but not saved;
    3. resumed with a time limit: stops after PPO's 3rd update, checkpointed inside PPO;
    4. the CLI resumes it with the run's own config (3's, time limit included), lifting the limit: PPO's
       4th and 5th updates.
    What each part returned and left behind is kept for the tests."""
    run_dir = tmp_path_factory.mktemp("resumed")
    seen = SimpleNamespace(run_dir=run_dir)
    cli = [f"--run-dir={run_dir}", "--no-tensorboard"]
    with ahead_takes() as takes, recorded(ahead_lib, "warn") as warned:
        takes.begin()
        with recorded(train_cli, "print") as out:
            seen.cli_stop = train_main(cli + ["--config", "configs/quick.yaml", *TINY, STAGES, PLAIN,
                                              f"bc.updates={BC_UPDATES - 1}", f"ppo.updates={PPO_UPDATES - 1}",
                                              "run.time_limit_s=1e-6", "run.checkpoint_every=100"])
        seen.cli_stop_out, seen.time_limit_meta = "\n".join(out), checkpoints(run_dir).read_meta()

        takes.begin()
        seen.preempted = job_lib.run(tiny_job("run.checkpoint_every=2"), run_dir, resume=True, tensorboard=False,
                                     stop_after=BC_UPDATES - 1 + 3)
        seen.preempted_latest = checkpoints(run_dir).latest_step()
        seen.preempted_meta = checkpoints(run_dir).read_meta()
        seen.preempted_logged = [x["step"] for x in records(run_dir)]

        takes.begin()
        seen.in_ppo = job_lib.run(tiny_job("run.time_limit_s=1e-6"), run_dir, resume=True, tensorboard=False)
        seen.in_ppo_meta = checkpoints(run_dir).read_meta()

        takes.begin()
        with recorded(train_cli, "print") as out:
            seen.cli_resume = train_main(cli + ["--resume", "run.time_limit_s=0"])
        seen.cli_resume_out = "\n".join(out)
    seen.policy, seen.meta, seen.latest = checkpoints(run_dir).restore_policy()
    seen.taken, seen.ahead_warnings = takes.parts, warned
    return seen


@pytest.mark.slow
def test_job_writes_metrics_checkpoints_and_config(uninterrupted):
    run_dir = uninterrupted.run_dir
    assert_finite_tree(uninterrupted.variables)
    lines = records(run_dir)
    keys = set().union(*lines)
    assert {"bc/action_ce", "train/success", "train/policy", "ppo/sps", "bc/sps"} <= keys
    assert [x["step"] for x in lines] == list(range(1, LAST + 1))
    for stage, first in (("bc", 0), ("ppo", BC_UPDATES)):  # each stage's first logged update carries its start-up times
        assert lines[first][f"{stage}/first_update_s"] > 0 and lines[first][f"{stage}/pool_build_s"] > 0
        assert f"{stage}/first_update_s" not in lines[first + 1]
    assert (run_dir / "config.yaml").is_file()
    assert checkpoints(run_dir).latest_step() == LAST


@pytest.mark.slow
def test_each_stage_validates_at_its_end_unless_eval_every_is_zero(uninterrupted, tmp_path):
    lines = records(uninterrupted.run_dir)
    assert [x["step"] for x in lines if "eval/success" in x] == [BC_UPDATES, LAST]  # the last BC and PPO updates
    job_lib.run(tiny_config("run.stages=[bc]", "bc.updates=1", "eval.every=0"), tmp_path, tensorboard=False)
    lines = records(tmp_path)
    assert lines and not any("eval/success" in x for x in lines)


@pytest.mark.slow
def test_compiling_stages_ahead_changes_no_number(uninterrupted, resumed):
    # `uninterrupted` jitted every update in its stages; `resumed` ran the same updates compiled ahead, all
    # but BC's first (part 1 jitted it; the ahead-compiled BC update ran the 2nd and 3rd)
    assert not uninterrupted.taken
    assert {name for part in resumed.taken for name in part} == {"bc/update", "bc/probe", "ppo/update"}
    assert_trees_equal(resumed.policy["variables"], uninterrupted.variables)
    assert untimed(resumed.run_dir) == untimed(uninterrupted.run_dir)


@pytest.mark.slow
def test_each_stage_runs_the_update_compiled_for_it_ahead(resumed):
    cli_start, both_stages, *in_ppo = resumed.taken
    assert not cli_start  # run.compile_ahead=false
    assert set(both_stages) == {"bc/update", "bc/probe", "ppo/update"}
    assert [set(part) for part in in_ppo] == [{"ppo/update"}, {"ppo/update"}]  # BC done: not compiled
    assert all(isinstance(p, CompiledOrJitted) and p.uses_compiled for part in resumed.taken for p in part.values())
    assert not any("compiling it again" in w or "ahead failed" in w for w in resumed.ahead_warnings)


@pytest.mark.slow
def test_resume_gives_identical_parameters(uninterrupted, resumed):
    assert resumed.preempted is None and resumed.in_ppo is None
    meta = resumed.preempted_meta
    assert (meta["stage"], meta["stage_update"]) == ("ppo", 2)  # part 3 resumed there
    assert (resumed.in_ppo_meta["stage"], resumed.in_ppo_meta["stage_update"]) == ("ppo", 3)  # so did part 4
    assert resumed.latest == LAST
    assert_trees_equal(resumed.policy["variables"], uninterrupted.variables)
    assert_trees_equal(resumed.policy["loc_variables"], uninterrupted.loc)


@pytest.mark.slow
def test_resume_logs_each_step_once(uninterrupted, resumed):
    assert resumed.preempted is None
    assert resumed.preempted_latest == BC_UPDATES + 2  # PPO's 2nd update saved (run.checkpoint_every=2) ...
    assert resumed.preempted_logged == list(range(1, BC_UPDATES + 4))  # ... its 3rd logged, not saved
    assert [x["step"] for x in records(resumed.run_dir)] == list(range(1, LAST + 1))
    assert untimed(resumed.run_dir) == untimed(uninterrupted.run_dir)


@pytest.mark.slow
def test_sigkill_then_resume_reproduces_the_uninterrupted_run(uninterrupted, tmp_path):
    """The job in a subprocess (compiling ahead, run.checkpoint_every=2), killed once it has a
    checkpoint, then resumed here: the parameters and metrics.jsonl of `uninterrupted`."""
    killed = tmp_path / "killed"
    process = start_training(killed, STAGES, f"bc.updates={BC_UPDATES}", f"ppo.updates={PPO_UPDATES}",
                             "run.checkpoint_every=2")
    wait_for(lambda: latest_checkpoint(killed) is not None, process, "the first checkpoint")
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert latest_checkpoint(killed) < LAST
    variables, loc = job_lib.run(tiny_job("run.checkpoint_every=2"), killed, resume=True, tensorboard=False)
    assert_trees_equal((variables, loc), (uninterrupted.variables, uninterrupted.loc))
    assert [x["step"] for x in records(killed)] == list(range(1, LAST + 1))
    assert untimed(killed) == untimed(uninterrupted.run_dir)


@pytest.mark.slow
def test_resume_with_another_config_is_refused(uninterrupted):
    with pytest.raises(CheckpointError, match="another config"):
        job_lib.Job(tiny_job(PLAIN, "ppo.lr=1e-3"), uninterrupted.run_dir, resume=True, tensorboard=False)


@pytest.mark.slow
def test_time_limit_checkpoints_and_stops_then_resume_is_identical(uninterrupted, resumed):
    assert resumed.cli_stop == 0  # `job.run` returned None (the CLI says so below)
    meta = resumed.time_limit_meta  # its config: run.checkpoint_every=100
    assert (meta["stage"], meta["stage_update"]) == ("bc", 1)  # saved at once, off the checkpoint cadence
    assert resumed.in_ppo is None  # part 3's time limit, with run.checkpoint_every=1
    assert_trees_equal(resumed.policy["variables"], uninterrupted.variables)


@pytest.mark.slow
def test_resume_may_lengthen_the_current_and_later_stages(resumed):
    # part 1 ran BC_UPDATES - 1 and PPO_UPDATES - 1 updates and stopped inside BC; part 2 one more of each
    assert resumed.time_limit_meta["config"]["bc"]["updates"] == BC_UPDATES - 1
    assert resumed.time_limit_meta["config"]["ppo"]["updates"] == PPO_UPDATES - 1
    assert resumed.time_limit_meta["stage"] == "bc"
    meta = resumed.meta
    assert (meta["stage"], meta["stage_update"], meta["completed"]) == ("ppo", PPO_UPDATES, True)


@pytest.mark.slow
def test_resume_may_not_change_a_finished_stage_or_go_below_the_checkpoint(uninterrupted):
    run_dir = uninterrupted.run_dir  # its latest checkpoint is PPO's last update
    with pytest.raises(CheckpointError, match="bc.updates differ"):
        job_lib.Job(tiny_job(PLAIN, f"bc.updates={BC_UPDATES + 1}"), run_dir, resume=True, tensorboard=False)
    with pytest.raises(CheckpointError, match="past the"):
        job_lib.Job(tiny_job(PLAIN, f"ppo.updates={PPO_UPDATES - 1}"), run_dir, resume=True, tensorboard=False)


@pytest.mark.slow
def test_a_finished_run_resumes_with_a_stage_added_after_its_last_one(uninterrupted, resumed, tmp_path):
    job_lib.run(tiny_config("run.stages=[bc]", f"bc.updates={BC_UPDATES}", PLAIN), tmp_path, tensorboard=False)
    with pytest.raises(CheckpointError, match="bc.lr differ"):  # a stage that ran keeps its settings
        job_lib.Job(tiny_job(PLAIN, "bc.lr=1e-2"), tmp_path, resume=True, tensorboard=False)
    with pytest.raises(CheckpointError, match="run.stages differ"):  # stages come only after the last one
        job_lib.Job(tiny_config("run.stages=[ppo,bc]", f"bc.updates={BC_UPDATES}", PLAIN), tmp_path, resume=True,
                    tensorboard=False)
    # compiling ahead, PPO takes `resumed`'s programs (jitted on restored arrays, it would compile its own)
    variables, loc = job_lib.run(tiny_job(), tmp_path, resume=True, tensorboard=False)
    assert_trees_equal((variables, loc), (uninterrupted.variables, uninterrupted.loc))  # as if run in one go
    assert latest_checkpoint(tmp_path) == LAST


def test_only_stages_after_the_last_one_may_be_added_on_resume():
    assert job_lib.appended_stages(["pretrain", "bc"], ("pretrain", "bc", "dagger", "ppo")) == ("dagger", "ppo")
    assert job_lib.appended_stages(["bc"], ("pretrain", "bc")) == ()
    assert job_lib.appended_stages(["bc", "ppo"], ("bc",)) == ()
    assert job_lib.appended_stages(["bc"], ("bc",)) == ()


@pytest.mark.slow
def test_a_fresh_run_never_overwrites_an_existing_run(uninterrupted):
    with pytest.raises(CheckpointError, match="already holds checkpoints"):
        job_lib.Job(tiny_job(PLAIN), uninterrupted.run_dir, tensorboard=False)


@pytest.mark.slow
def test_cli_stops_at_its_time_limit_and_resumes_with_the_runs_own_config(resumed):
    assert resumed.cli_stop == 0
    assert "stopped at run.time_limit_s" in resumed.cli_stop_out
    # --resume alone: the run's config.yaml (TINY sizes, part 3's time limit), lifted by run.time_limit_s=0, or
    # it would stop again after one of the 2 updates left
    own = resumed.in_ppo_meta
    assert own["config"]["run"]["time_limit_s"] > 0 and PPO_UPDATES - own["stage_update"] >= 2
    assert resumed.cli_resume == 0
    assert "done:" in resumed.cli_resume_out
    assert resumed.meta["completed"] and resumed.meta["stage"] == "ppo"


def test_resume_without_checkpoint_is_a_clear_cli_error(tmp_path, capsys):
    code = train_main(["--config", "configs/quick.yaml", "--run-dir", str(tmp_path), "--resume", "--no-tensorboard"])
    assert code == 2
    assert "holds no checkpoint" in capsys.readouterr().err


@pytest.mark.slow
def test_corrupted_checkpoint_is_a_clear_error(uninterrupted, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(uninterrupted.run_dir, copy)
    latest = copy / "checkpoints" / str(LAST)
    for f in (latest / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"garbage")
    (latest / "meta" / "metadata").write_text("{not json")
    with pytest.raises(CheckpointError, match="partial or corrupted"):
        Checkpointer(copy / "checkpoints").read_meta()
    shutil.rmtree(latest / "meta")
    with pytest.raises(CheckpointError):
        job_lib.Job(tiny_job(PLAIN), copy, resume=True, tensorboard=False)


@pytest.mark.parametrize("xla_says, cli_says", [
    ("INVALID_ARGUMENT: Reshape input and output shapes must be the same, got 1x8x4 -> 1x8x4x32",
     "XLA could not compile or run the program"),
    ("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 9.1GiB", "ran out of memory"),
])
def test_an_xla_failure_is_one_clear_line_that_names_the_last_checkpoint(tmp_path, capsys, monkeypatch,
                                                                         xla_says, cli_says):
    def failing(cfg, run_dir, **_):
        raise jax.errors.JaxRuntimeError(xla_says)

    monkeypatch.setattr(job_lib, "run", failing)
    args = ["--config", "configs/quick.yaml", "--run-dir", str(tmp_path), "--no-tensorboard"]
    assert train_main(args) == train_cli.XLA_FAILURE_STATUS
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and cli_says in err and xla_says in err
    assert "no checkpoint was written yet" in err and "Traceback" not in err
    monkeypatch.setattr(train_cli, "latest_checkpoint_step", lambda run_dir: 7)
    assert train_main(args) == train_cli.XLA_FAILURE_STATUS
    assert f"latest: step 7); continue with: python -m memonav_jax.train --run-dir {tmp_path} --resume" in \
        capsys.readouterr().err


def test_bad_override_is_refused_before_compiling(tmp_path, capsys):
    assert train_main(["--run-dir", str(tmp_path), "ppo.lrr=1"]) == 2
    assert "did you mean 'ppo.lr'" in capsys.readouterr().err
    assert train_main(["--run-dir", str(tmp_path), "ppo.num_envs=-3"]) == 2
    for bad, says in (("eval.every=-1", "eval.every must be >= 0"), ("run.time_limit_s=-5", "run.time_limit_s must be >= 0")):
        capsys.readouterr()
        assert train_main(["--run-dir", str(tmp_path), bad]) == 2
        assert says in capsys.readouterr().err


@pytest.mark.slow
def test_nan_stops_training_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    """BC's second update starts from NaN parameters (as after a step that blew up) and its loss is NaN.
    The NaN is put into the update's input rather than caused by a huge learning rate, which would
    compile a BC update of its own (the learning rate is a constant of the program)."""
    calls, program = [], job_lib.Job.program

    def poisoned(self, name, jitted):
        update = program(self, name, jitted)
        if name != "bc/update":
            return update

        def diverging(params, state, carry):
            calls.append(name)
            if len(calls) == 2:
                state = state.replace(params=jax.tree_util.tree_map(lambda x: jnp.full_like(x, jnp.nan), state.params))
            return update(params, state, carry)

        return diverging

    monkeypatch.setattr(job_lib.Job, "program", poisoned)
    with pytest.raises(job_lib.TrainingDiverged, match="last good checkpoint"):
        job_lib.run(tiny_config("run.stages=[bc]", "bc.updates=3", PLAIN), tmp_path, tensorboard=False)
    assert len(calls) == 2  # it stopped at the first non-finite update
    ckpt = Checkpointer(tmp_path / "checkpoints")
    policy, _, step = ckpt.restore_policy()
    assert step == 1
    assert_finite_tree(policy["variables"])


@pytest.mark.slow
def test_pretrain_stage_reports_recall(tmp_path):
    job_lib.run(tiny_config("run.stages=[pretrain]"), tmp_path, tensorboard=False)
    lines = records(tmp_path)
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


def test_a_checkpoint_written_before_a_key_existed_resumes_and_real_changes_are_named():
    from memonav_jax import configlib
    from memonav_jax.config import load_config

    cfg = load_config("configs/quick.yaml")
    older = configlib.to_dict(cfg)
    del older["agent"]["goal_in_fusion"], older["dagger"]["rehearsal_envs"]  # keys added since, at their defaults
    assert job_lib.resume_changes(older, cfg, "bc") == set()
    older["agent"]["hidden"] += 1
    older["bc"]["updates"] += 7  # the current stage's length may change
    assert job_lib.resume_changes(older, cfg, "bc") == {"agent.hidden"}
    older["agent"]["no_such_key"] = 1
    with pytest.raises(CheckpointError, match="no_such_key"):
        job_lib.resume_changes(older, cfg, "bc")
