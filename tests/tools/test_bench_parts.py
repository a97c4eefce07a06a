"""tools/bench_parts.py: every part of a BC and a PPO update is timed (tiny config, CPU)."""

from __future__ import annotations

import json

import jax
import pytest

from memonav_jax import world
from memonav_jax.acting.actor import Actor
from memonav_jax.train import job as job_lib
from memonav_jax.train import ppo
from memonav_jax.train.state import new_train_state
from tests.helpers import TINY, tiny_config
from tools import bench_parts

PARTS = ["bc/expert_segment", "bc/replay_forward", "bc/replay_grad", "bc/update",
         "ppo/policy_segment", "ppo/minibatch_grad", "ppo/update"]


def timed_parts(capsys, *args: str) -> list[str]:
    assert bench_parts.main(["--config", "configs/quick.yaml", "--repeats", "1", "--scenes", "1", *args, *TINY]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    for x in lines:
        assert x["seconds"] > 0 and x["compile_s"] > 0 and x["update_env_steps_per_s"] > 0
    return [x["part"] for x in lines]


@pytest.mark.slow
@pytest.mark.ci
def test_every_part_of_a_stage_is_timed(capsys):
    assert timed_parts(capsys, "--stages", "bc") == [p for p in PARTS if p.startswith("bc/")]


@pytest.mark.slow  # compiles both stages' updates and their pieces: minutes on CPU
def test_every_part_is_timed(capsys):
    assert timed_parts(capsys) == PARTS


@pytest.mark.slow
@pytest.mark.ci
def test_env_steps_per_update_are_the_steps_the_segments_record():
    cfg = tiny_config()
    actor, key = Actor(world.make_env(cfg), cfg.agent), jax.random.PRNGKey(0)
    params = world.episode_params(actor.env, world.scene_bank(cfg, "train"), cfg.pool.kind, cfg.pool.size, 0)
    state = new_train_state(job_lib.fresh_policy(cfg, key), job_lib.fresh_loc(actor, cfg, key),
                            ppo.ppo_optimizer(cfg.ppo), key)
    for builder, segment in ((bench_parts.bc_parts, "bc/expert_segment"), (bench_parts.ppo_parts, "ppo/policy_segment")):
        parts, steps = builder(actor, cfg, params, state, key)
        fn, fn_args = parts[segment]
        records = jax.jit(fn)(*fn_args)[1]
        time_steps, envs = jax.tree_util.tree_leaves(records)[0].shape[:2]  # records are (T, B, ...)
        assert steps == time_steps * envs


def test_bad_arguments_are_refused(capsys):
    assert bench_parts.main(["--config", "configs/quick.yaml", "no_such.key=1"]) == 2
    assert "no_such" in capsys.readouterr().err


def test_overrides_may_follow_the_stages():
    args = bench_parts.parse_args(["--stages", "bc", "agent.compute_dtype=bfloat16"])
    assert args.stages == ["bc"] and args.overrides == ["agent.compute_dtype=bfloat16"]
    with pytest.raises(SystemExit):
        bench_parts.parse_args(["--stages", "bc,rl"])
