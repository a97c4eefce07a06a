"""tools/plot_episode.py and tools/sweep_forgetting.py end to end on a tiny fake run directory
(untrained quick.yaml-sized policy saved as a checkpoint, no training), their error paths, and
their small helpers."""

import importlib.util
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from memonav_jax import configlib, world
from memonav_jax.acting.actor import Actor
from memonav_jax.checkpoint import Checkpointer
from memonav_jax.config import load_config
from memonav_jax.env import episodes, scenes
from memonav_jax.train import job

ROOT = pathlib.Path(__file__).resolve().parents[2]
MAX_STEPS = 16
NUM_BOXES = 16
CONFIG = [f"env.max_steps={MAX_STEPS}", f"scenes.num_boxes={NUM_BOXES}", "agent.similarity_threshold=0.99",
          "agent.vis_blocks=[1, 1, 1, 1]", "agent.graph_layers=1"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def load_tool(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


plot_episode = load_tool("plot_episode")
sweep_forgetting = load_tool("sweep_forgetting")


def walking_policy(cfg, actor):
    """Untrained variables whose STOP logit is pushed down, so every episode runs to max_steps."""
    # jitted init with an rbg key compiles in a third of the time of eager / threefry init
    variables = jax.jit(job.fresh_policy, static_argnums=0)(cfg, jax.random.key(0, impl="rbg"))
    loc_variables = jax.jit(lambda k: job.fresh_loc(actor, cfg, k))(jax.random.key(1, impl="rbg"))
    params = jax.tree_util.tree_map(lambda x: x, variables["params"])
    params["actor"]["bias"] = jnp.array([-30.0, 0.0, 0.0, 0.0], jnp.float32)
    return {**variables, "params": params}, loc_variables


@pytest.fixture(scope="module")
def fake_run(tmp_path_factory):
    """(run directory with one BC checkpoint, a 2-episode 1goal_easy dataset file on a procedural house)."""
    root = tmp_path_factory.mktemp("fake_run")
    cfg = load_config(str(ROOT / "configs" / "quick.yaml"), CONFIG)
    actor = Actor(world.make_env(cfg), cfg.agent)
    variables, loc_variables = walking_policy(cfg, actor)
    meta = {"stage": "bc", "stage_update": 1, "completed": True, "config": configlib.to_dict(cfg)}
    Checkpointer(root / "run" / "checkpoints").save(1, {"update": np.int32(1)}, meta,
                                                    policy={"variables": variables, "loc_variables": loc_variables})
    house = scenes.generate_scene(int(scenes.scene_ids("val", 1)[0]), NUM_BOXES)
    dataset = episodes.make_dataset([house], "1goal_easy", 2, seed=0, split="val", num_boxes=NUM_BOXES)
    episodes.save_dataset(dataset, str(root / "val_easy.json"))
    return root / "run", root / "val_easy.json"


def assert_png(path: pathlib.Path) -> None:
    assert path.is_file(), f"{path} was not written"
    assert path.read_bytes()[:8] == PNG_MAGIC and path.stat().st_size > 2000, path


# ----------------------------------------------------------------------------- plot_episode


def test_plot_episode_writes_pictures_and_animation(fake_run, tmp_path, capsys):
    run, _ = fake_run
    out = tmp_path / "pics"
    rc = plot_episode.main(["--checkpoint", str(run), "--pool-kind", "1goal_easy", "--count", "2", "--ids", "1", "0",
                            "--steps", "3", "-1", "99", "--out", str(out), "--gif", "--mp4", "--max-frames", "5",
                            "--forget", "0.5"])
    assert rc == 0, capsys.readouterr().err
    for episode in (0, 1):
        for name in (f"episode{episode}_step004.png", f"episode{episode}_step{MAX_STEPS:03d}.png",
                     f"episode{episode}_ltm.png"):
            assert_png(out / name)
        with Image.open(out / f"episode{episode}.gif") as gif:
            assert gif.n_frames == 5
    assert sorted(p.name for p in out.glob("*.png")) == sorted(
        f"episode{e}_{kind}.png" for e in (0, 1) for kind in ("step004", f"step{MAX_STEPS:03d}", "ltm"))
    if not (out / "episode0.mp4").is_file():
        assert "imageio-ffmpeg" in capsys.readouterr().err


def test_plot_episode_rejects_a_missing_checkpoint(tmp_path, capsys):
    rc = plot_episode.main(["--checkpoint", str(tmp_path / "nowhere"), "--pool-kind", "1goal_easy", "--ids", "0",
                            "--out", str(tmp_path)])
    assert rc == 2 and "does not exist" in capsys.readouterr().err


def test_plot_episode_rejects_bad_ids_and_files(fake_run, tmp_path, capsys):
    run, dataset = fake_run
    rc = plot_episode.main(["--checkpoint", str(run), "--episodes", str(dataset), "--ids", "0", "7",
                            "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "[7] are outside" in err and "2 episodes" in err
    rc = plot_episode.main(["--checkpoint", str(run), "--episodes", str(tmp_path / "none.json"), "--ids", "0",
                            "--out", str(tmp_path)])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    for bad in (["--forget", "1.5"], ["--ids", "-1"], ["--pool-kind", "5goal"]):
        args = ["--checkpoint", str(run), "--out", str(tmp_path), "--ids", "0", "--pool-kind", "1goal_easy"] + bad
        with pytest.raises(SystemExit):
            plot_episode.parse_args(args)


def test_resolve_steps_and_check_ids():
    assert plot_episode.resolve_steps([3, -1, 99, 0, -100], 10) == [0, 3, 9]
    assert plot_episode.check_ids([2, 0, 2], 3, "x") == [2, 0]
    with pytest.raises(plot_episode.PlotError, match=r"\[3\] are outside x"):
        plot_episode.check_ids([0, 3], 3, "x")
    assert plot_episode.frame_steps(16, 5) == [0, 4, 8, 11, 15]
    assert plot_episode.frame_steps(3, 100) == [0, 1, 2]
    assert plot_episode.forgetting_overrides(0.0) == ["agent.forgetting=false"]
    assert plot_episode.forgetting_overrides(None) == []


# ----------------------------------------------------------------------------- sweep_forgetting


def test_sweep_writes_json_table_and_figure(fake_run, tmp_path, capsys):
    run, dataset = fake_run
    out = tmp_path / "sweep"
    # one fraction keeps the test fast (each p compiles the evaluation); p = 0 is checked below
    rc = sweep_forgetting.main(["--checkpoint", str(run), "--episodes", str(dataset), "--fractions", "0.5",
                                "--out", str(out), "--seed", "3"])
    assert rc == 0, capsys.readouterr().err
    record = json.loads((out / "sweep.json").read_text())
    rows = record["datasets"]["val_easy"]["by_fraction"]
    assert [r["p"] for r in rows] == [0.5] and record["seed"] == 3
    summary = rows[0]["summary"]
    assert summary["episodes"] == 2 and 0.0 <= summary["ppl"] <= 1.0 and summary["steps"] == MAX_STEPS
    assert summary["forgotten_nodes"] >= max(1.0, 0.5 * summary["nodes"] - 1), "p = 0.5 forgets ⌊N/2⌋ nodes"
    table = (out / "sweep.md").read_text().strip().splitlines()
    assert table[0] == "| p | val_easy SR / PR | val_easy SPL / PPL |"
    assert [line.split("|")[1].strip() for line in table[2:]] == ["0.5"]
    assert_png(out / "sweep.png")


@pytest.mark.parametrize("fraction, forgetting", [(0.0, False), (0.4, True)])
def test_sweep_switches_forgetting_per_fraction(fake_run, fraction, forgetting):
    from memonav_jax.acting.restore import load_policy

    cfg, *_ = load_policy(fake_run[0], overrides=sweep_forgetting.forgetting_overrides(fraction))
    assert cfg.agent.forgetting is forgetting
    assert not forgetting or cfg.agent.forget_fraction == fraction


def test_sweep_rejects_bad_arguments(fake_run, tmp_path, capsys):
    run, dataset = fake_run
    rc = sweep_forgetting.main(["--checkpoint", str(run), "--episodes", str(tmp_path / "no.json"),
                                "--out", str(tmp_path)])
    assert rc == 2 and "do not exist" in capsys.readouterr().err
    rc = sweep_forgetting.main(["--checkpoint", str(tmp_path / "nowhere"), "--episodes", str(dataset),
                                "--out", str(tmp_path)])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    for fractions in (["1.0"], ["0.2", "0.2"], ["-0.1"]):
        with pytest.raises(SystemExit):
            sweep_forgetting.parse_args(["--checkpoint", "r", "--episodes", "e", "--out", "o",
                                         "--fractions", *fractions])


def test_sweep_table_and_json_helpers():
    summary = lambda v, half: {"pr": v, "pr_lo": v - half, "pr_hi": v + half, "ppl": v / 2,
                               "ppl_lo": float("nan"), "ppl_hi": float("nan")}
    rows = [{"p": 0.0, "summary": summary(0.5, 0.1)}, {"p": 0.2, "summary": summary(0.25, 0.05)}]
    datasets = {"a": {"by_fraction": rows}}
    lines = sweep_forgetting.markdown(datasets, [0.0, 0.2]).splitlines()
    assert lines[2] == "| 0 | 50.0 ± 10.0 | 25.0 |" and lines[3] == "| 0.2 | 25.0 ± 5.0 | 12.5 |"
    assert sweep_forgetting.json_ready({"x": [float("nan"), 1.0], "y": float("inf")}) == {"x": [None, 1.0], "y": None}


# ----------------------------------------------------------------------------- evaluate CLI


def test_evaluate_cli_writes_metrics_and_table_reproducibly(fake_run, tmp_path, capsys):
    from memonav_jax.evaluate.cli import main as evaluate_main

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
    assert first["datasets"] == second["datasets"]


def test_evaluate_cli_refuses_bad_episode_files(fake_run, tmp_path, capsys):
    from memonav_jax.evaluate.cli import main as evaluate_main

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
