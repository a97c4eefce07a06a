"""Shared pretrained encoders (`run.encoders_from`): refused when they are not the ones the run
would pretrain, and, for the models compare.py varies, exactly those."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax import configlib
from memonav_jax.checkpoint import CheckpointError
from memonav_jax.train import encoders
from memonav_jax.train import job as job_lib
from tests.helpers import assert_trees_equal, tiny_config


def toy_variables(scale: float = 1.0):
    variables = {"params": {"visual_encoder": {"w": jnp.full((2, 3), scale)}, "actor": {"b": jnp.zeros(4)}},
                 "batch_stats": {"visual_encoder": {"mean": jnp.full((3,), scale)}}}
    return variables, {"params": {"conv": jnp.full((5,), scale)}}


def test_load_gives_the_source_encoders_and_keeps_the_rest(tmp_path):
    config = configlib.to_dict(tiny_config())
    source_vars, source_loc = toy_variables(2.0)
    encoders.save(tmp_path, config, source_vars, source_loc, {"vis_pretrain/loss": 0.5})
    mine = configlib.to_dict(tiny_config("agent.variant=vgm", "run.time_limit_s=5"))
    fresh_vars, fresh_loc = toy_variables(0.0)
    variables, loc, metrics = encoders.load(tmp_path, mine, job_lib.BOOKKEEPING_KEYS, fresh_vars, fresh_loc)
    assert_trees_equal(variables["params"]["visual_encoder"], source_vars["params"]["visual_encoder"])
    assert_trees_equal(variables["batch_stats"], source_vars["batch_stats"])
    assert_trees_equal(variables["params"]["actor"], fresh_vars["params"]["actor"])  # the policy stays fresh
    assert_trees_equal(loc, source_loc)
    assert metrics == {"vis_pretrain/loss": 0.5}


def test_a_source_saved_before_a_key_existed_is_read_with_that_keys_default(tmp_path):
    config = configlib.to_dict(tiny_config())
    older = json.loads(json.dumps(config))
    del older["dagger"]["rehearsal_envs"]  # a key added since, at its default
    source_vars, source_loc = toy_variables(2.0)
    encoders.save(tmp_path, older, source_vars, source_loc, {})
    variables, _, _ = encoders.load(tmp_path, config, job_lib.BOOKKEEPING_KEYS, *toy_variables(0.0))
    assert_trees_equal(variables["params"]["visual_encoder"], source_vars["params"]["visual_encoder"])


def test_load_refuses_other_pretraining_missing_files_and_corruption(tmp_path):
    config = configlib.to_dict(tiny_config())
    encoders.save(tmp_path, config, *toy_variables(), {})
    fresh = toy_variables(0.0)
    other = configlib.to_dict(tiny_config("vis_pretrain.steps=7", "agent.embed_dim=8"))
    with pytest.raises(CheckpointError, match=r"another config \(agent.embed_dim, vis_pretrain.steps differ"):
        encoders.load(tmp_path, other, job_lib.BOOKKEEPING_KEYS, *fresh)
    with pytest.raises(CheckpointError, match="holds no encoders.msgpack"):
        encoders.load(tmp_path / "nowhere", config, job_lib.BOOKKEEPING_KEYS, *fresh)
    bigger = {"params": {"visual_encoder": {"w": jnp.zeros((3, 3))}, "actor": {"b": jnp.zeros(4)}},
              "batch_stats": {"visual_encoder": {"mean": jnp.zeros(3)}}}
    with pytest.raises(CheckpointError, match="other shapes"):
        encoders.load(tmp_path, config, job_lib.BOOKKEEPING_KEYS, bigger, fresh[1])
    (tmp_path / encoders.TREE_FILE).write_bytes(b"\x00not msgpack")
    with pytest.raises(CheckpointError, match="cannot be read"):
        encoders.load(tmp_path, config, job_lib.BOOKKEEPING_KEYS, *fresh)
    (tmp_path / encoders.META_FILE).write_text("{")
    with pytest.raises(CheckpointError, match="unreadable"):
        encoders.load(tmp_path, config, job_lib.BOOKKEEPING_KEYS, *fresh)


PRETRAINED = ("run.stages=[pretrain,bc]", "vis_pretrain.steps=2", "vis_pretrain.batch=4", "bc.updates=1",
              "run.compile_ahead=false", "eval.every=0")


@pytest.mark.slow
def test_a_model_started_from_another_models_encoders_equals_its_own_run(tmp_path):
    """memonav, vgm, cnnlstm and goal_match pretrain bit-identical encoders, and vgm started from
    memonav's (pretrain skipped) ends its BC exactly where vgm's own run does."""
    job_lib.run(tiny_config(*PRETRAINED), tmp_path / "memonav", tensorboard=False)
    own = job_lib.run(tiny_config(*PRETRAINED, "agent.variant=vgm"), tmp_path / "vgm", tensorboard=False)
    for name, key in (("cnnlstm", "agent.variant=cnnlstm"), ("goal_match", "agent.goal_match=true")):
        job_lib.run(tiny_config(*PRETRAINED, key), tmp_path / name, tensorboard=False, stop_after=3)
    shared = job_lib.run(tiny_config(*PRETRAINED, "agent.variant=vgm", f"run.encoders_from={tmp_path / 'memonav'}"),
                         tmp_path / "vgm_shared", tensorboard=False)
    first, *others = ((tmp_path / run / encoders.TREE_FILE).read_bytes()
                      for run in ("memonav", "vgm", "cnnlstm", "goal_match"))
    assert all(other == first for other in others), "the variants pretrained different encoders"
    assert_trees_equal(shared, own)
    records = [json.loads(x) for x in (tmp_path / "vgm_shared" / "metrics.jsonl").read_text().splitlines()]
    assert not any(k.startswith("pretrain/") for r in records for k in r), "pretrain ran although shared"
    assert np.isfinite(records[0]["vis_pretrain/loss"])  # the source's scores, with BC's first record
    assert not (tmp_path / "vgm_shared" / encoders.TREE_FILE).exists()
