"""A user's own MJCF scenes end to end: episodes with tools/make_episodes.py --scenes, training with
scenes.source=mjcf, evaluation on them; and evaluation of that checkpoint on a committed
data/episodes file, whose procedural 64-box houses are rebuilt from the file, not from the run's
config (16-box MJCF scenes)."""

import json
import pathlib
import warnings

import pytest

from memonav_jax.env.scenes.mjcf import MJCFApproximationWarning
from memonav_jax.evaluate.cli import main as evaluate_main
from memonav_jax.train.__main__ import main as train_main
from tests.helpers import TINY
from tools.make_episodes import main as make_episodes_main

pytestmark = pytest.mark.slow  # user MJCF scenes end to end

ROOT = pathlib.Path(__file__).resolve().parents[2]
# The fixture's run is bound by its compiles (each program a minute on 2 cores), so it trains as
# little as still makes a policy checkpoint on the MJCF scenes: one BC update (the expert's streams
# and the imitation pool on those scenes, checkpointed; the evaluate tests act the policy in them),
# and no validation during training (a probe and an episode loop compiled for it alone).
SMALLEST_TRAINING = ["run.stages=[bc]", "bc.updates=1", "eval.every=0"]
NUM_BOXES = 16
ROOM = """<mujoco><worldbody>
  <geom type="plane" size="4 4 0.1" pos="2 2 0"/>
  <geom type="box" pos="2 -0.05 1.3" size="2.1 0.05 1.3"/><geom type="box" pos="2 4.05 1.3" size="2.1 0.05 1.3"/>
  <geom type="box" pos="-0.05 2 1.3" size="0.05 2.1 1.3"/><geom type="box" pos="4.05 2 1.3" size="0.05 2.1 1.3"/>
  <body pos="2.6 1.4 0"><geom name="table" type="box" pos="0 0 0.4" size="0.4 0.3 0.4" euler="0 0 25"/></body>
</worldbody></mujoco>"""
# Two rooms joined by a 1 m doorway, far from the origin, with a cylinder approximated by its box.
TWO_ROOMS = """<mujoco><worldbody>
  <geom type="plane" size="4 4 0.1" pos="-30 12 2"/>
  <geom type="box" pos="-30 9.45 3.2" size="2.6 0.05 1.2"/><geom type="box" pos="-30 13.55 3.2" size="2.6 0.05 1.2"/>
  <geom type="box" pos="-32.55 11.5 3.2" size="0.05 2.1 1.2"/><geom type="box" pos="-27.45 11.5 3.2" size="0.05 2.1 1.2"/>
  <geom type="box" pos="-30 10.25 3.2" size="0.05 0.8 1.2"/><geom type="box" pos="-30 12.75 3.2" size="0.05 0.8 1.2"/>
  <geom name="bin" type="cylinder" pos="-31.5 12.5 2.3" size="0.2 0.3"/>
</worldbody></mujoco>"""


@pytest.fixture(scope="module")
def user_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("user_scenes")
    scenes_dir = root / "scenes"
    scenes_dir.mkdir()
    (scenes_dir / "room.xml").write_text(ROOM)
    (scenes_dir / "two_rooms.xml").write_text(TWO_ROOMS)
    episodes_file = root / "mine.json"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MJCFApproximationWarning)
        assert make_episodes_main(["--scenes", str(scenes_dir), "--kind", "1goal_easy", "--count", "4",
                                   "--num-boxes", str(NUM_BOXES), "--out", str(episodes_file)]) == 0
        run = root / "run"
        assert train_main(["--config", str(ROOT / "configs" / "quick.yaml"), "--run-dir", str(run), "--no-tensorboard",
                           *TINY, *SMALLEST_TRAINING, "scenes.source=mjcf", f"scenes.paths=[{scenes_dir}]",
                           f"scenes.num_boxes={NUM_BOXES}"]) == 0
    return run, episodes_file


def test_episode_file_names_the_mjcf_files(user_run):
    _, episodes_file = user_run
    data = json.loads(episodes_file.read_text())
    assert data["scenes"]["source"] == "mjcf" and data["scenes"]["num_boxes"] == NUM_BOXES
    assert [f["path"].rsplit("/", 1)[-1] for f in data["scenes"]["files"]] == ["room.xml", "two_rooms.xml"]
    assert {e["scene_id"] for e in data["episodes"]} == {0, 1}


def test_evaluate_on_the_user_scenes(user_run, tmp_path):
    run, episodes_file = user_run
    out = tmp_path / "eval.json"
    assert evaluate_main(["--checkpoint", str(run), "--episodes", str(episodes_file), "--out", str(out)]) == 0
    result = json.loads(out.read_text())["datasets"]["mine"]
    assert len(result["episodes"]) == 4 and 0.0 <= result["summary"]["sr"] <= 1.0


def test_evaluate_rebuilds_the_committed_files_houses_not_the_runs_scenes(user_run, tmp_path):
    run, _ = user_run
    committed = ROOT / "data" / "episodes" / "val_1goal_hard.json"
    out = tmp_path / "eval.json"
    assert evaluate_main(["--checkpoint", str(run), "--episodes", str(committed), "--limit", "2",
                          "--out", str(out)]) == 0
    episodes = json.loads(out.read_text())["datasets"]["val_1goal_hard"]["episodes"]
    assert len(episodes) == 2 and all(e["scene_id"] >= 80 for e in episodes)  # val houses, 64 boxes each
