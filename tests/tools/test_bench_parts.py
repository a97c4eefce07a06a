"""tools/bench_parts.py: every part of a BC and a PPO update is timed (tiny config, CPU)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))

import bench_parts  # noqa: E402

from tests.helpers import TINY  # noqa: E402


def test_every_part_is_timed_and_the_update_is_the_whole(capsys):
    assert bench_parts.main(["--config", "configs/quick.yaml", "--repeats", "1", "--scenes", "1", *TINY]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["part"] for x in lines] == ["bc/expert_segment", "bc/replay_forward", "bc/replay_grad", "bc/update",
                                          "ppo/policy_segment", "ppo/minibatch_grad", "ppo/update"]
    for x in lines:
        assert x["seconds"] > 0 and x["update_env_steps_per_s"] > 0
    assert {x["share_of_update"] for x in lines if x["part"].endswith("/update")} == {1.0}


def test_bad_arguments_are_refused(capsys):
    assert bench_parts.main(["--config", "configs/quick.yaml", "no_such.key=1"]) == 2
    assert "no_such" in capsys.readouterr().err


def test_overrides_may_follow_the_stages():
    args = bench_parts.parse_args(["--stages", "bc", "agent.compute_dtype=bfloat16"])
    assert args.stages == ["bc"] and args.overrides == ["agent.compute_dtype=bfloat16"]
    with pytest.raises(SystemExit):
        bench_parts.parse_args(["--stages", "bc,rl"])
