"""tools/plot_episode.py and tools/sweep_forgetting.py end to end on a tiny fake run directory
(untrained quick.yaml-sized policy saved as a checkpoint, no training), their error paths, and
their small helpers."""

import json
import pathlib

import pytest
from PIL import Image

from tests.fake_run import MAX_STEPS, PNG_MAGIC, write_fake_run
from tools import plot_episode, sweep_forgetting


@pytest.fixture(scope="module")
def fake_run(tmp_path_factory):
    return write_fake_run(tmp_path_factory.mktemp("fake_run"))


def assert_png(path: pathlib.Path) -> None:
    assert path.is_file(), f"{path} was not written"
    assert path.read_bytes()[:8] == PNG_MAGIC and path.stat().st_size > 2000, path


# ----------------------------------------------------------------------------- plot_episode


@pytest.mark.slow
def test_plot_episode_writes_pictures_and_animation(fake_run, tmp_path, capsys):
    run, _ = fake_run
    out = tmp_path / "pics"
    rc = plot_episode.main(["--checkpoint", str(run), "--pool-kind", "1goal_easy", "--count", "2", "--ids", "1", "0",
                            "--steps", "3", "-1", "99", "--out", str(out), "--gif", "--mp4", "--max-frames", "5",
                            "--forget", "0.5"])
    assert rc == 0, capsys.readouterr().err
    for episode in (0, 1):
        for name in (f"episode{episode}_step004.png", f"episode{episode}_step{MAX_STEPS:03d}.png",
                     f"episode{episode}_ltm.png", f"episode{episode}_stop.png"):
            assert_png(out / name)
        with Image.open(out / f"episode{episode}.gif") as gif:
            assert gif.n_frames == 5
    assert sorted(p.name for p in out.glob("*.png")) == sorted(
        f"episode{e}_{kind}.png" for e in (0, 1) for kind in ("step004", f"step{MAX_STEPS:03d}", "ltm", "stop"))
    if not (out / "episode0.mp4").is_file():
        assert "imageio-ffmpeg" in capsys.readouterr().err


def test_plot_episode_rejects_a_missing_checkpoint(tmp_path, capsys):
    rc = plot_episode.main(["--checkpoint", str(tmp_path / "nowhere"), "--pool-kind", "1goal_easy", "--ids", "0",
                            "--out", str(tmp_path)])
    assert rc == 2 and "does not exist" in capsys.readouterr().err


@pytest.mark.slow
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


@pytest.mark.slow
def test_sweep_writes_json_table_and_figure(fake_run, tmp_path, capsys, monkeypatch):
    run, dataset = fake_run
    monkeypatch.setenv("MEMONAV_COMMIT", "abc1234")
    out = tmp_path / "sweep"
    rc = sweep_forgetting.main(["--checkpoint", str(run), "--episodes", str(dataset), "--fractions", "0", "0.5",
                                "--out", str(out), "--seed", "3"])
    assert rc == 0, capsys.readouterr().err
    record = json.loads((out / "sweep.json").read_text())
    rows = record["datasets"]["val_easy"]["by_fraction"]
    assert [r["p"] for r in rows] == [0.0, 0.5] and record["seed"] == 3
    assert record["commit"] == "abc1234", "the sweep records the code's commit ($MEMONAV_COMMIT here)"
    kept, halved = (r["summary"] for r in rows)
    assert halved["episodes"] == 2 and 0.0 <= halved["ppl"] <= 1.0 and halved["steps"] == MAX_STEPS
    assert halved["forgotten_nodes"] >= max(1.0, 0.5 * halved["nodes"] - 1), "p = 0.5 forgets ⌊N/2⌋ nodes"
    assert kept["forgotten_nodes"] == 0.0
    table = (out / "sweep.md").read_text().strip().splitlines()
    assert table[0] == "| p | val_easy SR / PR | val_easy SPL / PPL |"
    assert [line.split("|")[1].strip() for line in table[2:]] == ["0", "0.5"]
    assert_png(out / "sweep.png")


@pytest.mark.slow
def test_every_fraction_in_one_batch_equals_its_own_evaluation(fake_run):
    import jax
    import numpy as np

    from memonav_jax import world
    from memonav_jax.acting.restore import load_policy
    from memonav_jax.evaluate.batch import evaluate_pool, evaluate_pool_at_fractions

    run, dataset = fake_run
    _, actor, variables, loc = load_policy(run, overrides=["agent.forgetting=true"])
    actor = world.dataset_actor(actor, str(dataset))
    _, params = world.dataset_params(actor.env, str(dataset))
    key = jax.random.PRNGKey(4)
    together = evaluate_pool_at_fractions(actor, variables, loc, params, key, [0.0, 0.5])
    for fraction, batched in zip([0.0, 0.5], together):
        over = ["agent.forgetting=false"] if fraction == 0 else ["agent.forgetting=true", f"agent.forget_fraction={fraction}"]
        _, alone_actor, *_ = load_policy(run, overrides=over)
        alone = evaluate_pool(world.dataset_actor(alone_actor, str(dataset)), variables, loc, params, key)
        for name in ("steps", "path_length", "nodes", "forgotten", "action_counts"):
            np.testing.assert_allclose(batched[name], alone[name], rtol=1e-5, err_msg=f"p={fraction} {name}")


@pytest.mark.slow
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
