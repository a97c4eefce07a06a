"""The evaluate CLI end to end on a tiny fake run directory: metrics JSON and table, reproducible;
bad episode files refused."""

import json
import subprocess

import jax
import pytest

from memonav_jax.evaluate.cli import main as evaluate_main
from memonav_jax.provenance import COMMIT_ENV, code_commit
from tests.fake_run import MAX_STEPS, write_fake_run

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fake_run(tmp_path_factory):
    return write_fake_run(tmp_path_factory.mktemp("fake_run"))


def test_evaluate_cli_writes_metrics_and_table_reproducibly(fake_run, tmp_path, capsys):
    run, dataset = fake_run
    outs = [tmp_path / "a.json", tmp_path / "b.json"]
    for out in outs:
        assert evaluate_main(["--checkpoint", str(run), "--episodes", str(dataset), "--noise", "--forget", "0.5",
                              "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| val_easy | 2 |" in table and "SPL / PPL" in table
    first, second = (json.loads(p.read_text()) for p in outs)
    summary = first["datasets"]["val_easy"]["summary"]
    assert {"sr", "spl", "pr", "ppl", "reference_ppl", "sr_lo", "sr_hi", "steps", "nodes", "forgotten_nodes"} <= set(summary)
    assert len(first["datasets"]["val_easy"]["episodes"]) == 2
    assert summary["steps"] == MAX_STEPS  # the walking policy never stops
    assert summary["stop/calls"] == 0 and summary["stop/precision"] is None and summary["stop/stops"] == 0
    assert sum(summary[f"stop/steps_{b}"] for b in ("lt_0.5m", "0.5_1m", "1_2m", "gt_2m")) == 2 * MAX_STEPS
    assert "STOP precision" in table and "| val_easy | – |" in table
    assert summary["end/step_limit"] == 2 and summary["actions/stop_share"] == 0.0 and "turns reversed" in table
    episode = first["datasets"]["val_easy"]["episodes"][0]
    assert episode["ended_by"] == "step_limit" and sum(episode["actions"].values()) == MAX_STEPS
    assert first["datasets"] == second["datasets"]
    assert first["config"]["agent"]["forget_fraction"] == 0.5 and first["config"]["env"]["motion"]["noise"] is True
    assert first["commit"] == code_commit() and first["commit"]  # this checkout's, or $MEMONAV_COMMIT


def test_code_commit_prefers_the_environment_and_reads_git_otherwise(monkeypatch):
    monkeypatch.setenv(COMMIT_ENV, "abc123")
    assert code_commit() == "abc123"
    monkeypatch.delenv(COMMIT_ENV)
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert code_commit().startswith(head) and len(head) == 40


def test_evaluate_cli_refuses_bad_episode_files(fake_run, tmp_path, capsys):
    run, dataset = fake_run
    assert evaluate_main(["--checkpoint", str(run), "--episodes", str(tmp_path / "none.json"), "--out",
                          str(tmp_path / "o.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    data = json.loads(dataset.read_text())
    data["episodes"][0]["goals"][0][:2] = [0.05, 0.05]  # in the outer wall: inside an obstacle
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    assert evaluate_main(["--checkpoint", str(run), "--episodes", str(bad), "--out", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and str(data["episodes"][0]["episode_id"]) in err


def test_an_xla_failure_is_one_clear_line(fake_run, tmp_path, capsys, monkeypatch):
    from memonav_jax.cli import XLA_FAILURE_STATUS
    from memonav_jax.evaluate import cli as evaluate_cli

    def failing(args):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 30GiB")

    monkeypatch.setattr(evaluate_cli, "evaluate_all", failing)
    run, dataset = fake_run
    out = tmp_path / "o.json"
    assert evaluate_main(["--checkpoint", str(run), "--episodes", str(dataset), "--chunk", "512",
                          "--out", str(out)]) == XLA_FAILURE_STATUS
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "ran out of memory" in err and "--chunk (now 512)" in err
    assert not out.exists()


def test_evaluate_cli_plays_the_expert_when_asked(fake_run, tmp_path, capsys):
    run, dataset = fake_run
    out = tmp_path / "expert.json"
    assert evaluate_main(["--checkpoint", str(run), "--episodes", str(dataset), "--expert", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["policy"] == "expert" and "turns reversed" in capsys.readouterr().out
    summary = result["datasets"]["val_easy"]["summary"]
    assert summary["nodes"] == 0.0 and summary["end/stop"] + summary["end/step_limit"] + summary["end/stuck"] == 2
    stops = summary["actions/stop_share"] * sum(e["steps"] for e in result["datasets"]["val_easy"]["episodes"])
    assert round(stops) == summary["end/stop"]  # 1-goal: the expert stops once, and that ends the episode
