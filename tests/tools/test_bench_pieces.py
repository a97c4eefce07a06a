"""tools/bench_pieces.py end to end on a tiny config (CPU): every piece timed, its item count the
batch its function really processes, its timings within the wall-clock time of the run."""

from __future__ import annotations

import json
import time

import jax
import pytest

from memonav_jax import world
from memonav_jax.acting.actor import Actor
from memonav_jax.train import job as job_lib
from tests.helpers import TINY, tiny_config
from tools import bench_pieces

PIECES = ["render", "f_loc", "f_vis_forward", "f_vis_grad", "agent_forward", "agent_grad"]
# Every test here builds the pieces of one config at one size (TINY, one scene, 8 panoramas, 4 envs):
# each piece compiles once, the other tests load it from the persistent compilation cache.
CONFIG = list(TINY)
SIZES = ["--panoramas", "8", "--envs", "4", "--scenes", "1"]


def json_lines(text: str) -> list[dict]:
    return [json.loads(x) for x in text.splitlines()]


@pytest.mark.slow
def test_bench_pieces_times_every_piece_within_the_runs_wall_clock(capsys):
    args = ["--config", "configs/quick.yaml", *SIZES, "--repeats", "1"]
    start = time.perf_counter()
    assert bench_pieces.main(args + CONFIG) == 0
    wall = time.perf_counter() - start
    out = capsys.readouterr()
    assert "pool of 16 episodes ready" in out.err and "agent_grad: 4 items" in out.err
    lines = json_lines(out.out)
    assert [x["piece"] for x in lines] == PIECES
    assert [x["items"] for x in lines] == [8, 8, 8, 8, 4, 4]
    assert all(x["seconds"] > 0 and x["compile_s"] > 0 for x in lines)
    assert sum(x["compile_s"] + x["seconds"] for x in lines) < wall  # each piece also ran once untimed


@pytest.mark.slow
def test_each_pieces_item_count_is_the_batch_it_processes():
    cfg = tiny_config("scenes.train_count=1")  # the config of the bench_pieces runs: their programs
    actor, key = Actor(world.make_env(cfg), cfg.agent), jax.random.PRNGKey(0)
    env_params = world.episode_params(actor.env, world.scene_bank(cfg, "train"), cfg.pool.kind, cfg.pool.size, 0)
    variables, loc_variables = job_lib.fresh_policy(cfg, key), job_lib.fresh_loc(actor, cfg, key)
    pieces = bench_pieces.pieces(actor, cfg, env_params, variables, loc_variables, key, panoramas=8, envs=4)
    rendered = jax.jit(pieces["render"][0])(*pieces["render"][1])
    assert rendered["rgb"].shape[0] == pieces["render"][2] == 8
    for name in ("f_loc", "f_vis_forward"):
        fn, fn_args, items = pieces[name]
        assert jax.jit(fn)(*fn_args).shape[0] == items == 8
    agent_batches = {leaf.shape[0] for leaf in jax.tree_util.tree_leaves(bench_pieces.agent_inputs(cfg, key, 4))}
    assert agent_batches == {pieces["agent_forward"][2]} == {pieces["agent_grad"][2]} == {4}


@pytest.mark.slow
def test_bench_pieces_cost_mode_counts_more_work_for_a_gradient(capsys):
    args = ["--config", "configs/quick.yaml", *SIZES, "--cost"]
    assert bench_pieces.main(args + CONFIG) == 0
    cost = {x["piece"]: x for x in json_lines(capsys.readouterr().out)}
    assert list(cost) == PIECES
    assert cost["f_vis_grad"]["gflop_per_item"] > 1.5 * cost["f_vis_forward"]["gflop_per_item"] > 0
    assert cost["agent_grad"]["gflop_per_item"] > cost["agent_forward"]["gflop_per_item"] > 0


def test_bench_pieces_refuses_bad_input(capsys):
    assert bench_pieces.main(["--config", "configs/quick.yaml", "no_such.key=1"]) == 2
    assert "no_such" in capsys.readouterr().err
