"""tests.integration.learning_report runs end to end on a few updates and reports each stage."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from memonav_jax.env.navenv import EnvParams
from tests.integration import learning_report
from tests.integration.test_learning import with_shuffled_goals


def test_shuffled_goals_give_each_episode_the_next_ones_panoramas_and_keep_its_goals():
    pool = SimpleNamespace(goal_xy=np.arange(3.0))
    params = EnvParams(bank=None, pool=pool, goal_rgb=np.arange(3)[:, None] * np.ones((3, 2), np.uint8),
                       goal_depth=np.arange(3.0)[:, None] * np.ones((3, 2)))
    shuffled = with_shuffled_goals(params)
    np.testing.assert_array_equal(np.asarray(shuffled.goal_rgb)[:, 0], [2, 0, 1])
    np.testing.assert_array_equal(np.asarray(shuffled.goal_depth)[:, 0], [2.0, 0.0, 1.0])
    assert shuffled.pool is pool


@pytest.mark.slow  # compiles a BC and a DAgger update and the evaluation: minutes on CPU
def test_learning_report_measures_both_stages_on_both_pools(capsys):
    # as many training as held-out episodes (32), so that both pools' evaluations are one program; the
    # smallest nets (the report's measuring is under test, not the recipe's learning)
    argv = ["--train-episodes", "32", "--bc-updates", "1", "--dagger-updates", "1", "--train-on-shuffled-goals",
            "--vis-from-probe", "2", "--narrow-vision", "bc.num_envs=4", "dagger.num_envs=4", "agent.vis_blocks=[1]",
            "agent.graph_layers=1", "agent.lstm_layers=1"]
    assert learning_report.main(argv) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    imitation = [r["imitation"] for r in rows if "imitation" in r]
    assert len(imitation) == 1 and set(imitation[0]) == {"accuracy", "acc/stop", "acc/forward", "acc/left", "acc/right",
                                                           "acc/change"}
    assert all(0.0 <= v <= 1.0 for v in imitation[0].values())
    assert all(r["train_on_shuffled_goals"] and r["vis_from_probe"] == 2 for r in rows)
    rows = [r for r in rows if "imitation" not in r]
    runs = {(r["stage"], r["pool"], r["policy"]) for r in rows if "pool" in r}
    pools = ("held_out", "training", "held_out_shuffled_goals", "training_shuffled_goals")
    assert runs == {(s, p, g) for s in ("bc", "dagger") for p in pools for g in ("greedy", "sampled")}
    for r in rows:
        if "pool" in r:
            assert 0.0 <= r["success"] <= 1.0 and 0.0 <= r["ended_by_stop"] <= 1.0 and r["steps"] > 0
        else:
            assert 0.0 <= r["p_stop_within_1m"] <= 1.0 and 0.0 <= r["p_stop_beyond_2m"] <= 1.0
    assert all(r["train_episodes"] == 32 and r["bc_updates"] == 1 for r in rows)
