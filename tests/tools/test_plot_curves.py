"""tools/plot_curves.py: env-step axis from the run's config, the figure, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

from memonav_jax.configlib import save_yaml as save_config
from tests.helpers import tiny_config
from tools import plot_curves


def _write_run(tmp_path: Path) -> tuple[Path, Path]:
    cfg = tiny_config("pretrain.steps=3", "bc.updates=4", "dagger.updates=2", "ppo.updates=2")
    config = tmp_path / "config.yaml"
    save_config(cfg, config)
    rows = [{"step": 3, "pretrain/loss": 1.0}] + [
        {"step": 3 + u, "bc/accuracy": 0.2 * u} for u in range(1, 5)] + [
        {"step": 7 + u, "dagger/action_ce": 0.1 * u} for u in range(1, 3)] + [
        {"step": 9 + u, "train/success": 0.1 * u} for u in range(1, 3)]
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return metrics, config


def test_env_steps_follow_the_stage_layout(tmp_path):
    metrics, config = _write_run(tmp_path)
    layout = plot_curves.stage_layout(config)
    cfg = tiny_config()
    bc_rate = cfg.bc.num_envs * cfg.bc.clip_len
    dagger_rate, ppo_rate = cfg.dagger.num_envs * cfg.dagger.rollout_len, cfg.ppo.num_envs * cfg.ppo.rollout_len
    assert layout == {"pretrain": (0, 0), "bc": (3, bc_rate), "dagger": (7, dagger_rate), "ppo": (9, ppo_rate)}
    x = plot_curves.env_steps(plot_curves.read_metrics(metrics), layout)
    after_bc = 4 * bc_rate
    after_dagger = after_bc + 2 * dagger_rate
    assert x == [0, bc_rate, 2 * bc_rate, 3 * bc_rate, after_bc, after_bc + dagger_rate, after_dagger,
                 after_dagger + ppo_rate, after_dagger + 2 * ppo_rate]


def test_cli_writes_a_png_and_names_missing_metrics(tmp_path, capsys):
    metrics, config = _write_run(tmp_path)
    out = tmp_path / "fig" / "curve.png"
    assert plot_curves.main([str(metrics), "--config", str(config), "--out", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    said = capsys.readouterr().out
    assert "bc/accuracy" in said and "not in the file: bc/action_ce" in said


def test_cli_refuses_a_broken_file(tmp_path, capsys):
    bad = tmp_path / "metrics.jsonl"
    bad.write_text('{"step": 1}\nnot json\n')
    assert plot_curves.main([str(bad), "--out", str(tmp_path / "x.png")]) == 2
    assert "metrics.jsonl:2" in capsys.readouterr().err
    assert plot_curves.main([str(tmp_path / "absent.jsonl"), "--out", str(tmp_path / "x.png")]) == 2


def test_a_step_logged_twice_keeps_its_last_record(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1, "bc/accuracy": 0.1}\n{"step": 2, "bc/accuracy": 0.2}\n'
                    '{"step": 2, "bc/accuracy": 0.3}\n{"step": 3, "bc/accuracy": 0.4}\n')
    assert [r["bc/accuracy"] for r in plot_curves.read_metrics(path)] == [0.1, 0.3, 0.4]


def test_a_prefix_plots_every_key_of_its_group_in_one_panel(tmp_path, capsys):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1, "stop/p_stop_lt_0.5m": 0.1, "stop/p_stop_gt_2m": 0.3, "stop/precision": 0.2}\n'
                    '{"step": 2, "stop/p_stop_lt_0.5m": 0.4, "stop/p_stop_gt_2m": 0.2, "acc/stop": 0.5}\n')
    rows = plot_curves.read_metrics(path)
    assert plot_curves.panels(rows, ["stop/p_stop_", "acc/stop", "stop/", "eval/"]) == {
        "stop/p_stop_": ["stop/p_stop_gt_2m", "stop/p_stop_lt_0.5m"], "acc/stop": ["acc/stop"],
        "stop/": ["stop/p_stop_gt_2m", "stop/p_stop_lt_0.5m", "stop/precision"]}
    assert plot_curves.panels(rows, ["stop/p_stop"]) == {}  # no "/" or "_" at the end: an exact key
    out = tmp_path / "stop.png"
    assert plot_curves.main([str(path), "--out", str(out), "--metrics", "stop/", "acc/", "eval/"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert "(stop/, acc/); not in the file: eval/" in capsys.readouterr().out

