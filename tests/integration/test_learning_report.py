"""tests.integration.learning_report runs end to end on a few updates and reports each stage."""

from __future__ import annotations

import json

import pytest

from tests.integration import learning_report


@pytest.mark.slow  # compiles a BC and a DAgger update and the evaluation: minutes on CPU
def test_learning_report_measures_both_stages_on_both_pools(capsys):
    argv = ["--train-episodes", "4", "--bc-updates", "1", "--dagger-updates", "1", "bc.num_envs=4", "dagger.num_envs=4"]
    assert learning_report.main(argv) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    runs = {(r["stage"], r["pool"], r["policy"]) for r in rows if "pool" in r}
    assert runs == {(s, p, g) for s in ("bc", "dagger") for p in ("held_out", "training") for g in ("greedy", "sampled")}
    for r in rows:
        if "pool" in r:
            assert 0.0 <= r["success"] <= 1.0 and 0.0 <= r["ended_by_stop"] <= 1.0 and r["steps"] > 0
        else:
            assert 0.0 <= r["p_stop_within_1m"] <= 1.0 and 0.0 <= r["p_stop_beyond_2m"] <= 1.0
    assert all(r["train_episodes"] == 4 and r["bc_updates"] == 1 for r in rows)
