"""docs/errors.md: every row's case is run here and must fail with the error text of its row."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from memonav_jax.checkpoint import Checkpointer, CheckpointError
from memonav_jax.config import load_config
from memonav_jax.configlib import ConfigError
from memonav_jax.env import episodes
from memonav_jax.env.episodes import EpisodeError
from memonav_jax.env.scenes.scene import stack_scenes
from memonav_jax.env.scenes.simple import box_room

ROOT = Path(__file__).resolve().parents[2]
TABLE = ROOT / "docs" / "errors.md"
WALL = np.array([-2.0, 0.0, 0.0], np.float32)  # on the west wall of the 4 m room centred at the origin


def table_rows() -> dict[str, str]:
    """{case: the text its error must contain} from docs/errors.md."""
    rows = {}
    for line in TABLE.read_text().splitlines():
        match = re.match(r"^\| `([\w-]+)` \|.*\| `(.+)` \|$", line)
        if match:
            rows[match[1]] = match[2]
    return rows


# ----------------------------------------------------------------------------- how each case fails


def error_of(call, *args, errors=(ConfigError, EpisodeError, CheckpointError, ValueError), **kwargs) -> str:
    with pytest.raises(errors) as info:
        call(*args, **kwargs)
    return str(info.value)


def cli_error(main, argv, capsys) -> str:
    """stderr of a CLI that must refuse `argv` with status 2 (argparse's own refusals included)."""
    capsys.readouterr()
    try:
        status = main(argv)
    except SystemExit as exc:
        status = exc.code
    assert status == 2
    return capsys.readouterr().err


def yaml_error(tmp_path, text: str) -> str:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    return error_of(load_config, str(path))


def room_episodes(count: int = 2):
    room = box_room(num_boxes=8, scene_id=7)
    bank = stack_scenes([room])
    eps, _ = episodes.sample_pool(bank, "1goal_easy", count, seed=0)
    return room, bank, eps


def pool_error(change) -> str:
    _, bank, eps = room_episodes()
    eps = [change(eps[0])] + eps[1:]
    return error_of(episodes.build_pool, eps, {7: 0}, bank, 1, errors=EpisodeError)


def dataset_file(tmp_path, change=lambda data: data) -> Path:
    room, _, _ = room_episodes()
    data = change(episodes.make_dataset([room], "1goal_easy", 2, seed=0, scene_source={"source": "room"}))
    path = tmp_path / "episodes.json"
    path.write_text(json.dumps(data))
    return path


def dataset_error(tmp_path, change=lambda data: data, text: str | None = None) -> str:
    path = dataset_file(tmp_path, change)
    if text is not None:
        path.write_text(text)
    room, _, _ = room_episodes()
    return error_of(episodes.load_dataset, str(path), {7: room}, errors=EpisodeError)


def first_episode(data: dict, **fields) -> dict:
    data["episodes"][0].update(fields)
    return data


def with_header(**fields):
    return lambda data: {**{k: v for k, v in data.items() if k not in fields or fields[k] is not None},
                         **{k: v for k, v in fields.items() if v is not None}} if fields else data


def without(key):
    return lambda data: {k: v for k, v in data.items() if k != key}


def train_main():
    from memonav_jax.train.__main__ import main

    return main


def evaluate_main():
    from memonav_jax.evaluate.cli import main

    return main


def sweep_main():
    from tools.sweep_forgetting import main

    return main


def summary_main():
    from tools.model_summary import main

    return main


def export_main():
    from memonav_jax.export import main

    return main


def config_case(*overrides):
    return lambda tmp_path, capsys: error_of(load_config, None, list(overrides))


def config_case_then_bank(*overrides):
    """The error of building the train scene bank of the config `overrides` name."""
    from memonav_jax import world

    return lambda tmp_path, capsys: error_of(world.scene_bank, load_config(None, list(overrides)), "train",
                                             errors=ConfigError)


def resume_missing(tmp_path, capsys):
    missing = tmp_path / "never_made"
    message = cli_error(train_main(), ["--run-dir", str(missing), "--resume"], capsys)
    assert not missing.exists()  # nothing is created
    return message


def resume_without_checkpoint(tmp_path, capsys):
    from memonav_jax.train.job import Job

    return error_of(Job, load_config("configs/quick.yaml"), tmp_path, resume=True, tensorboard=False)


def fresh_run_into_a_run(tmp_path, capsys):
    from memonav_jax.train.job import Job

    Checkpointer(tmp_path / "checkpoints").save(1, {"x": np.zeros(2, np.float32)}, {"stage": "bc"})
    return error_of(Job, load_config("configs/quick.yaml"), tmp_path, tensorboard=False)


def checkpoint_missing(tmp_path, capsys):
    return cli_error(export_main(), ["--checkpoint", str(tmp_path / "nowhere"), "--out", str(tmp_path / "e")], capsys)


def checkpoint_empty(tmp_path, capsys):
    return cli_error(export_main(), ["--checkpoint", str(tmp_path), "--out", str(tmp_path / "e")], capsys)


OPEN_FLOOR = ("<mujoco><worldbody><geom type='plane' size='5 5 0.1'/>"
              "<geom type='box' pos='1 1 0.5' size='0.3 0.3 0.5'/>{}</worldbody></mujoco>")
CLOSED_ROOM = ("<mujoco><worldbody><geom type='plane' size='5 5 0.1'/>"
               "<geom type='box' pos='2 -0.05 1' size='2.1 0.05 1'/><geom type='box' pos='2 4.05 1' size='2.1 0.05 1'/>"
               "<geom type='box' pos='-0.05 2 1' size='0.05 2.1 1'/><geom type='box' pos='4.05 2 1' size='0.05 2.1 1'/>"
               "<geom type='box' pos='2 2 0.4' size='0.3 0.3 0.4'/></worldbody></mujoco>")


def mjcf_error(tmp_path, xml: str, *overrides: str) -> str:
    """The error of building the scene bank of one MJCF file `xml` with `overrides`."""
    from memonav_jax import world

    path = tmp_path / "scene.xml"
    path.write_text(xml)
    cfg = load_config(None, ["scenes.source=mjcf", f"scenes.paths=[{path}]", *overrides])
    return error_of(world.scene_bank, cfg, "train", errors=ConfigError)


def mjcf_file_changed(tmp_path, capsys):
    from memonav_jax.env.scenes.source import mjcf_scenes

    path = tmp_path / "room.xml"
    path.write_text(CLOSED_ROOM)
    bank, record = mjcf_scenes([str(path)], num_boxes=16)
    data = episodes.make_dataset(bank, "1goal_easy", 2, seed=0, num_boxes=16, scene_source=record)
    episodes.save_dataset(data, str(tmp_path / "eps.json"))
    path.write_text(CLOSED_ROOM.replace("0.3 0.3 0.4", "0.3 0.3 0.5"))
    return error_of(episodes.load_dataset, str(tmp_path / "eps.json"), errors=EpisodeError)


EVALUATE = ["--checkpoint", "runs/x", "--episodes", "data/episodes/val_2goal.json", "--out", "o.json"]
SWEEP = ["--checkpoint", "runs/x", "--episodes", "data/episodes/val_2goal.json", "--out", "sweep/"]
LOOP = "base: bad.yaml\n"

CASES = {
    "config-file-missing": lambda tmp_path, capsys: error_of(load_config, str(tmp_path / "none.yaml")),
    "config-invalid-yaml": lambda tmp_path, capsys: yaml_error(tmp_path, "ppo: [1, 2\n"),
    "config-not-a-mapping": lambda tmp_path, capsys: yaml_error(tmp_path, "- ppo\n- bc\n"),
    "config-unknown-key": lambda tmp_path, capsys: yaml_error(tmp_path, "ppo: {lrr: 1}\n"),
    "config-base-loop": lambda tmp_path, capsys: yaml_error(tmp_path, LOOP),
    "config-nan": lambda tmp_path, capsys: yaml_error(tmp_path, "env: {success_distance: .nan}\n"),
    "override-unknown-key": config_case("ppo.lrr=1"),
    "override-unknown-section": config_case("pop.lr=1"),
    "override-without-value": config_case("ppo.lr"),
    "override-not-a-section": config_case("ppo.lr.x=1"),
    "override-wrong-type": config_case("ppo.epochs=1.5"),
    "override-nan": config_case("ppo.lr=.nan"),
    "override-inf": config_case("run.time_limit_s=.inf"),
    "override-bad-choice": config_case("agent.graph=gat"),
    "override-bad-episode-kind": config_case("pool.kind=2goals"),
    "override-variant-conflict": config_case("agent.variant=vgm", "agent.ltm=embedding"),
    "override-not-positive": config_case("ppo.num_envs=-3"),
    "override-indivisible": config_case("ppo.num_envs=10", "ppo.minibatches=3"),
    "override-probability": config_case("agent.forget_fraction=1.5"),
    "train-resume-without-run-dir": lambda tmp_path, capsys: cli_error(train_main(), ["--resume"], capsys),
    "evaluate-forget-out-of-range": lambda tmp_path, capsys: cli_error(evaluate_main(), EVALUATE + ["--forget", "1.5"],
                                                                       capsys),
    "evaluate-limit-not-positive": lambda tmp_path, capsys: cli_error(evaluate_main(), EVALUATE + ["--limit", "0"],
                                                                      capsys),
    "evaluate-expert-greedy": lambda tmp_path, capsys: cli_error(evaluate_main(), EVALUATE + ["--expert", "--greedy"],
                                                                 capsys),
    "sweep-fraction-out-of-range": lambda tmp_path, capsys: cli_error(sweep_main(), SWEEP + ["--fractions", "1.0"],
                                                                      capsys),
    "sweep-limit-not-positive": lambda tmp_path, capsys: cli_error(sweep_main(), SWEEP + ["--limit", "0"], capsys),
    "summary-non-agent-override": lambda tmp_path, capsys: cli_error(summary_main(), ["ppo.lr=1"], capsys),
    "evaluate-episode-file-missing": lambda tmp_path, capsys: cli_error(
        evaluate_main(), ["--checkpoint", str(tmp_path), "--episodes", str(tmp_path / "no.json"), "--out", "o.json"],
        capsys),
    "episodes-not-json": lambda tmp_path, capsys: dataset_error(tmp_path, text="{not json"),
    "episodes-wrong-format": lambda tmp_path, capsys: dataset_error(tmp_path, with_header(format="something.else")),
    "episodes-wrong-version": lambda tmp_path, capsys: dataset_error(tmp_path, with_header(version=99)),
    "episodes-unknown-kind": lambda tmp_path, capsys: dataset_error(tmp_path, with_header(kind="5goal")),
    "episodes-no-scenes-record": lambda tmp_path, capsys: error_of(
        episodes.load_dataset, str(dataset_file(tmp_path, without("scenes"))), errors=EpisodeError),
    "episodes-goal-count": lambda tmp_path, capsys: dataset_error(tmp_path, lambda d: first_episode(
        d, goals=d["episodes"][0]["goals"] * 2, geodesic=d["episodes"][0]["geodesic"] * 2)),
    "episodes-start-in-wall": lambda tmp_path, capsys: dataset_error(tmp_path, lambda d: first_episode(
        d, start=WALL.tolist())),
    "episodes-wrong-geodesic": lambda tmp_path, capsys: dataset_error(tmp_path, lambda d: first_episode(
        d, geodesic=[g + 5.0 for g in d["episodes"][0]["geodesic"]])),
    "pool-start-in-wall": lambda tmp_path, capsys: pool_error(lambda e: e.replace(start=WALL)),
    "pool-nan-goal": lambda tmp_path, capsys: pool_error(lambda e: e.replace(goals=np.full_like(e.goals, np.nan))),
    "pool-wrong-geodesic": lambda tmp_path, capsys: pool_error(lambda e: e.replace(geodesic=e.geodesic + 5.0)),
    "checkpoint-missing": checkpoint_missing,
    "checkpoint-empty-run-dir": checkpoint_empty,
    "run-dir-resume-missing": resume_missing,
    "run-dir-resume-no-checkpoint": resume_without_checkpoint,
    "run-dir-holds-a-run": fresh_run_into_a_run,
    "run-encoders-from-missing": lambda tmp_path, capsys: cli_error(
        train_main(), ["--run-dir", str(tmp_path / "run"), f"run.encoders_from={tmp_path / 'nowhere'}"], capsys),
    "mjcf-needs-paths": config_case("scenes.source=mjcf"),
    "mjcf-path-missing": config_case_then_bank("scenes.source=mjcf", "scenes.paths=[nowhere/]"),
    "mjcf-too-wide": lambda tmp_path, capsys: mjcf_error(
        tmp_path, OPEN_FLOOR.format("<geom type='box' pos='17 1 0.5' size='0.3 0.3 0.5'/>")),
    "mjcf-tilted-plane": lambda tmp_path, capsys: mjcf_error(
        tmp_path, OPEN_FLOOR.format("<geom type='plane' size='1 1 0.1' euler='30 0 0'/>")),
    "mjcf-no-enclosed-region": lambda tmp_path, capsys: mjcf_error(tmp_path, OPEN_FLOOR.format("")),
    "mjcf-start-blocked": lambda tmp_path, capsys: mjcf_error(tmp_path, OPEN_FLOOR.format(""), "scenes.start=[1, 1]"),
    "mjcf-too-many-geoms": lambda tmp_path, capsys: mjcf_error(tmp_path, CLOSED_ROOM, "scenes.num_boxes=6"),
    "mjcf-file-changed": mjcf_file_changed,
}


def test_the_table_has_at_least_25_cases_and_every_case_is_in_it():
    rows = table_rows()
    assert len(rows) >= 25
    assert set(rows) == set(CASES)


@pytest.mark.parametrize("case", sorted(table_rows()))
def test_each_row_fails_with_its_documented_error(case, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    message = CASES[case](tmp_path, capsys)
    expected = table_rows()[case]
    assert expected in message, f"{case}: {message!r} lacks {expected!r}"
