"""Shared test helpers: the tiniest training config, a "does not smoke" check, and a training job
in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from memonav_jax.checkpoint import Checkpointer
from memonav_jax.config import load_config

REPO = Path(__file__).resolve().parents[1]

# `--dist loadfile` hands each worker whole files in collection order (pyproject turns xdist's own
# reorder by test count off), the next file to whichever worker is nearly done: the files go longest
# first, so that none of the long ones starts last and the short ones even out the two workers at
# the end (each file's seconds in a full run on 2 CPU cores; those under ~8 s keep their order, after).
LONGEST_FIRST = ("tests/integration/test_learning.py", "tests/train/test_train_job.py",  # ~300 s, ~270 s
                 "tests/train/test_imitation.py", "tests/integration/test_multidevice.py",  # 70-100 s each
                 "tests/integration/test_job_signals.py", "tests/tools/test_bench_tools.py",
                 "tests/tools/test_bench_parts.py", "tests/integration/test_learning_report.py",  # 50-70 s
                 "tests/acting/test_replay.py", "tests/train/test_direction.py",
                 "tests/tools/test_compare.py", "tests/env/test_navenv.py", "tests/acting/test_actor.py",  # ~40 s
                 "tests/agent/test_policy.py", "tests/env/test_passable.py", "tests/integration/test_user_scenes.py",
                 "tests/env/test_render.py", "tests/tools/test_bench_pieces.py", "tests/acting/test_rendering.py",
                 "tests/env/test_motion.py", "tests/tools/test_tools_pictures.py", "tests/eval/test_export.py",
                 "tests/agent/test_graph.py", "tests/eval/test_evaluate_cli.py",  # 15-30 s
                 "tests/agent/test_agent.py", "tests/eval/test_trajectory.py", "tests/eval/test_batch.py",
                 "tests/env/test_geodesic.py")


TINY = [
    "env.panorama.height=8", "env.panorama.width=32", "env.max_steps=40",
    "scenes.source=room", "scenes.num_boxes=8", "scenes.room_size=4.0",
    "pool.kind=1goal_easy", "pool.size=16", "pool.refresh_every=100",
    "agent.embed_dim=16", "agent.hidden=16", "agent.capacity=8", "agent.vis_base_width=4",
    "agent.loc_base_width=4", "agent.ffn=16", "agent.heads=2", "agent.action_embed=4",
    "agent.max_degree=3", "agent.vis_blocks=[1]", "agent.graph_layers=1", "agent.lstm_layers=1",
    "pretrain.steps=2", "pretrain.batch=8", "pretrain.eval_every=2", "pretrain.eval_queries=8",
    "bc.updates=2", "bc.num_envs=4", "bc.clip_len=6",
    "dagger.updates=2", "dagger.num_envs=4", "dagger.rollout_len=5", "dagger.beta_updates=2",
    "ppo.updates=2", "ppo.num_envs=4", "ppo.rollout_len=5", "ppo.minibatches=2",
    "eval.every=1000", "eval.episodes=4", "eval.kind=1goal_easy",
    "run.log_every=1", "run.checkpoint_every=1",
]


def tiny_config(*overrides: str):
    """The smallest config that exercises every stage (8×32 panoramas, one 4 m room, one F_vis stage,
    one GATv2 and one LSTM layer: the tests are bound by XLA compiling their programs, and the
    agent's tests stack the paper's layer counts)."""
    return load_config("configs/quick.yaml", TINY + list(overrides))


def assert_finite_tree(tree) -> None:
    """Does not smoke: every leaf is finite."""
    for leaf in jax.tree_util.tree_leaves(tree):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64))), "non-finite value"


def assert_trees_equal(a, b) -> None:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def start_training(run_dir: Path, *overrides: str) -> subprocess.Popen:
    """`python -m memonav_jax.train` on the tiny config, sharing the tests' compilation cache (a
    program a test compiled in-process is a cache hit here); its stdout and stderr go to files
    beside `run_dir` (a pipe nobody reads would block it)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir)
    command = [sys.executable, "-m", "memonav_jax.train", "--config", "configs/quick.yaml", "--run-dir", str(run_dir),
               "--no-tensorboard", *TINY, *overrides]
    with open(f"{run_dir}.out", "w") as out, open(f"{run_dir}.err", "w") as err:
        return subprocess.Popen(command, cwd=REPO, env=env, stdout=out, stderr=err)


def training_output(run_dir: Path) -> tuple[str, str]:
    """(stdout, stderr) of the training started by `start_training(run_dir)`."""
    return Path(f"{run_dir}.out").read_text(), Path(f"{run_dir}.err").read_text()


def wait_for(condition, process: subprocess.Popen, what: str, timeout_s: float = 1200.0) -> None:
    """Polls `condition()` every 50 ms; fails if `process` exits first or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if process.poll() is not None:
            pytest.fail(f"training exited ({process.returncode}) before {what}:\n{process.args}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"no {what} within {timeout_s:.0f} s")
        time.sleep(0.05)


def latest_checkpoint(run_dir: Path) -> int | None:
    """The latest checkpoint step of the run in `run_dir`, None before its first."""
    folder = run_dir / "checkpoints"
    return Checkpointer(folder, create=False).latest_step() if folder.is_dir() else None
