"""tools/bench_parts.py: every part of a BC and a PPO update is timed (tiny config, CPU).

One run of every part (the default stages) is shared by the tests that read its lines, its builders'
env-step counts and its segments' records; the run of one stage builds the same programs at the same
config, so it loads them from the persistent compilation cache instead of compiling them again.
"""

from __future__ import annotations

import contextlib
import io
import json
from typing import NamedTuple

import jax
import pytest

from tests.helpers import TINY
from tools import bench_parts, timing

PARTS = ["bc/expert_segment", "bc/replay_forward", "bc/replay_grad", "bc/update",
         "ppo/policy_segment", "ppo/minibatch_grad", "ppo/update"]
# Every run here: TINY and one scene, the same in each run.
CONFIG = list(TINY)


class Run(NamedTuple):
    lines: list[dict]  # the JSON lines printed
    steps: dict[str, int]  # part -> the env-steps per update its stage's builder returned
    outputs: dict[str, object]  # part -> the output of its last timed call


def timed_parts(*args: str) -> Run:
    """bench_parts on the tiny config with `args`; every line's timings are positive."""
    steps, outputs, names = {}, {}, {}

    def recorded(builder):
        def build(*build_args):
            parts, stage_steps = builder(*build_args)
            steps.update(dict.fromkeys(parts, stage_steps))
            names.update({id(fn): name for name, (fn, _) in parts.items()})
            return parts, stage_steps
        return build

    def timed(fn, fn_args, repeats):
        result = timing.timed(fn, fn_args, repeats)
        outputs[names[id(fn)]] = result.output
        return result

    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        for builder in ("bc_parts", "ppo_parts"):
            mp.setattr(bench_parts, builder, recorded(getattr(bench_parts, builder)))
        mp.setattr(bench_parts, "timed", timed)
        status = bench_parts.main(["--config", "configs/quick.yaml", "--repeats", "1", "--scenes", "1", *args, *CONFIG])
    assert status == 0
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    for x in lines:
        assert x["seconds"] > 0 and x["compile_s"] > 0 and x["update_env_steps_per_s"] > 0
    return Run(lines, steps, outputs)


@pytest.fixture(scope="module")
def every_part() -> Run:
    """One run of the default stages (bc,ppo): compiles both stages' updates and their parts, minutes on CPU."""
    return timed_parts()


@pytest.mark.slow
def test_every_part_is_timed(every_part):
    assert [x["part"] for x in every_part.lines] == PARTS
    # each stage's shares are of its own whole update
    assert [x["share_of_update"] for x in every_part.lines if x["part"].endswith("/update")] == [1.0, 1.0]


@pytest.mark.slow
def test_every_part_of_a_stage_is_timed(every_part):
    ppo_only = timed_parts("--stages", "ppo")  # the programs of `every_part`'s PPO lines, from the cache
    assert [x["part"] for x in ppo_only.lines] == [p for p in PARTS if p.startswith("ppo/")]


@pytest.mark.slow
def test_env_steps_per_update_are_the_steps_the_segments_record(every_part):
    for segment in ("bc/expert_segment", "ppo/policy_segment"):
        records = every_part.outputs[segment][1]
        time_steps, envs = jax.tree_util.tree_leaves(records)[0].shape[:2]  # records are (T, B, ...)
        assert every_part.steps[segment] == time_steps * envs
    # and the env-steps/s printed are those steps over the seconds of the stage's whole update
    whole = {x["part"].split("/")[0]: x["seconds"] for x in every_part.lines if x["part"].endswith("/update")}
    for x in every_part.lines:
        stage = x["part"].split("/")[0]
        assert x["update_env_steps_per_s"] == pytest.approx(every_part.steps[x["part"]] / whole[stage])


def test_bad_arguments_are_refused(capsys):
    assert bench_parts.main(["--config", "configs/quick.yaml", "no_such.key=1"]) == 2
    assert "no_such" in capsys.readouterr().err


def test_overrides_may_follow_the_stages():
    args = bench_parts.parse_args(["--stages", "bc", "agent.compute_dtype=bfloat16"])
    assert args.stages == ["bc"] and args.overrides == ["agent.compute_dtype=bfloat16"]
    with pytest.raises(SystemExit):
        bench_parts.parse_args(["--stages", "bc,rl"])
