"""Export: the exported step equals the live model; missing or altered artefacts are refused."""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax import configlib, exported, world
from memonav_jax.acting.actor import Actor
from memonav_jax.agent import policy
from memonav_jax.agent.observation import ImageObservation
from memonav_jax.checkpoint import Checkpointer
from memonav_jax.export import main as export_main
from memonav_jax.train import job as job_lib
from tests.helpers import tiny_config


def export_untrained(tmp_path_factory, *overrides: str):
    """A tiny untrained policy (tiny_config + overrides) saved as a run directory, and its export
    through the CLI: (cfg, actor, variables, loc_variables, export_dir)."""
    cfg = tiny_config(*overrides)
    actor = Actor(world.make_env(cfg), cfg.agent)
    variables = job_lib.fresh_policy(cfg, jax.random.PRNGKey(0))
    loc = job_lib.fresh_loc(actor, cfg, jax.random.PRNGKey(1))
    run_dir = tmp_path_factory.mktemp("run")
    meta = {"stage": "bc", "stage_update": 1, "completed": True, "config": configlib.to_dict(cfg)}
    Checkpointer(run_dir / "checkpoints").save(1, {"x": jnp.zeros(1)}, meta,
                                                policy={"variables": variables, "loc_variables": loc})
    out = tmp_path_factory.mktemp("export")
    assert export_main(["--checkpoint", str(run_dir), "--out", str(out)]) == 0
    return cfg, actor, variables, loc, out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny untrained policy saved as a run directory, and its export."""
    return export_untrained(tmp_path_factory)


@functools.partial(jax.jit, static_argnames=("actor", "roll_goal"))
def live_step(actor, variables, loc, state, obs, start, changed, roll_goal=False):
    """The live model's step on the observation dict `obs`: F_loc of the current panorama (with
    agent.goal_match, of the goal's too: obs.goal_loc, rolled over the batch when `roll_goal`),
    then `policy.agent_step`.  Jitted: op by op, it compiles each of its hundreds of ops anew for
    every batch size."""
    live = ImageObservation.from_dict(obs)
    if actor.cfg.goal_match:
        goal_loc = actor.localise(loc, live.goal)
        live = live.replace(goal_loc=jnp.roll(goal_loc, 1, axis=0) if roll_goal else goal_loc)
    return policy.agent_step(variables, state, live, actor.localise(loc, live.current), start, changed, actor.cfg,
                             jax.random.PRNGKey(0))


def observations(cfg, batch, seed):
    rng = np.random.default_rng(seed)
    h, w = cfg.env.panorama.height, cfg.env.panorama.width
    rgb = lambda: jnp.asarray(rng.integers(0, 256, (batch, h, w, 3)), jnp.uint8)
    depth = lambda: jnp.asarray(rng.random((batch, h, w, 1)), jnp.float32)
    return {"rgb": rgb(), "depth": depth(), "goal_rgb": rgb(), "goal_depth": depth()}


@pytest.mark.slow
@pytest.mark.parametrize("batch", [1, 7])
def test_exported_step_equals_the_live_model(trained, batch):
    cfg, actor, variables, loc, out = trained
    loaded = exported.load(out)
    state_live = policy.initial_agent_state(cfg.agent, batch)
    state_exp = loaded.initial_state(batch)
    for t in range(3):
        obs = observations(cfg, batch, t)
        start = jnp.full((batch,), t == 0)
        changed = jnp.zeros((batch,), bool)
        out_live, state_live = live_step(actor, variables, loc, state_live, obs, start, changed)
        logits, value, state_exp = loaded.step(obs, state_exp, start, changed)
        np.testing.assert_allclose(logits, out_live.logits, atol=1e-5, rtol=1e-5)
        np.testing.assert_allclose(value, out_live.value, atol=1e-5, rtol=1e-5)
        action = jnp.argmax(out_live.logits, -1).astype(jnp.int32)
        state_live = state_live.replace(prev_action=action)
        state_exp = dict(state_exp, prev_action=action)


@pytest.mark.slow
def test_exported_goal_match_step_embeds_the_goal_itself_and_equals_the_live_model(tmp_path_factory):
    """With agent.goal_match the exported step computes the goal's F_loc embedding (obs.goal_loc
    of the live model) from the goal panoramas, so it takes the same inputs as any export."""
    cfg, actor, variables, loc, out = export_untrained(tmp_path_factory, "agent.goal_match=true")
    assert cfg.agent.goal_match
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["agent"]["goal_match"] is True
    h, w = cfg.env.panorama.height, cfg.env.panorama.width
    inputs = {item["name"]: (item["dtype"], item["shape"]) for item in manifest["inputs"]
              if not item["name"].startswith("state/")}
    assert inputs == {  # no obs/goal_loc: goal_rgb and goal_depth feed the goal match too
        "obs/rgb": ("uint8", ["b", h, w, 3]), "obs/depth": ("float32", ["b", h, w, 1]),
        "obs/goal_rgb": ("uint8", ["b", h, w, 3]), "obs/goal_depth": ("float32", ["b", h, w, 1]),
        "episode_start": ("bool", ["b"]), "goal_changed": ("bool", ["b"])}
    loaded = exported.load(out)
    batch = 3
    state_live, state_exp = policy.initial_agent_state(cfg.agent, batch), loaded.initial_state(batch)
    for t in range(3):
        obs = observations(cfg, batch, 10 + t)
        start, changed = jnp.full((batch,), t == 0), jnp.full((batch,), t == 2)
        out_live, next_live = live_step(actor, variables, loc, state_live, obs, start, changed)
        logits, value, state_exp = loaded.step(obs, state_exp, start, changed)
        np.testing.assert_allclose(logits, out_live.logits, atol=1e-7, rtol=1e-4)  # untrained logits are ~1e-3
        np.testing.assert_allclose(value, out_live.value, atol=1e-7, rtol=1e-4)
        if t == 1:  # the goal match is live: another goal embedding (the batch's next) changes the outputs
            out_other, _ = live_step(actor, variables, loc, state_live, obs, start, changed, roll_goal=True)
            assert not np.allclose(out_other.logits, out_live.logits, atol=1e-7, rtol=1e-4)
        action = jnp.argmax(out_live.logits, -1).astype(jnp.int32)
        state_live = next_live.replace(prev_action=action)
        state_exp = dict(state_exp, prev_action=action)


@pytest.mark.slow
def test_manifest_describes_the_export(trained):
    _, _, _, _, out = trained
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["format"] == "memonav_jax.exported_policy"
    assert manifest["observation"]["height"] == 8 and manifest["num_actions"] == 4
    assert set(manifest["sha256"]) == {"policy_step.stablehlo", "params.npz", "initial_state.npz"}


@pytest.mark.slow
def test_manifest_carries_the_input_spec(trained):
    cfg, _, _, _, out = trained
    manifest = json.loads((out / "manifest.json").read_text())
    inputs = {item["name"]: (item["dtype"], item["shape"]) for item in manifest["inputs"]}
    h, w = cfg.env.panorama.height, cfg.env.panorama.width
    assert inputs["obs/rgb"] == ("uint8", ["b", h, w, 3]) and inputs["obs/goal_rgb"] == ("uint8", ["b", h, w, 3])
    assert inputs["obs/depth"] == ("float32", ["b", h, w, 1]) and inputs["obs/goal_depth"] == ("float32", ["b", h, w, 1])
    assert inputs["episode_start"] == ("bool", ["b"]) and inputs["goal_changed"] == ("bool", ["b"])
    assert inputs["state/prev_action"] == ("int32", ["b"])
    assert sorted(k[len("state/"):] for k in inputs if k.startswith("state/")) == manifest["state_keys"]


def bad_inputs(cfg, loaded):
    """(description, obs, state, episode_start) cases with one wrong input, and the error's words."""
    obs, state, flag = observations(cfg, 2, 0), loaded.initial_state(2), jnp.zeros((2,), bool)
    h, w = cfg.env.panorama.height, cfg.env.panorama.width
    return [
        (dict(obs, rgb=obs["rgb"].astype(jnp.float32)), state, flag,
         rf"input obs/rgb: expected uint8 \(b, {h}, {w}, 3\) with b = the batch size 2, got float32 \(2, {h}, {w}, 3\)"),
        (dict(obs, depth=obs["depth"][:, :, :-1]), state, flag,
         rf"input obs/depth: expected float32 \(b, {h}, {w}, 1\).*got float32 \(2, {h}, {w - 1}, 1\)"),
        (obs, state, jnp.zeros((3,), bool), r"input episode_start: expected bool \(b\) with b = the batch size 2"),
        (obs, dict(state, prev_action=state["prev_action"].astype(jnp.float32)), flag,
         r"input state/prev_action: expected int32 \(b\).*got float32"),
        ({k: v for k, v in obs.items() if k != "goal_depth"}, state, flag, r"obs has no \['goal_depth'\]"),
        (obs, {k: v for k, v in state.items() if k != "prev_action"}, flag, r"missing \['state/prev_action'\]"),
    ]


@pytest.mark.slow
def test_wrong_inputs_get_a_clear_error(trained):
    cfg, _, _, _, out = trained
    loaded = exported.load(out)
    for obs, state, flag, message in bad_inputs(cfg, loaded):
        with pytest.raises(exported.ExportInputError, match=message):
            loaded.step(obs, state, flag, jnp.zeros((2,), bool))
    assert loaded.compiled_batch_sizes == []  # refused before compiling


@pytest.mark.slow
def test_step_compiles_once_per_batch_size(trained):
    from jax._src.dispatch import BACKEND_COMPILE_EVENT

    cfg, _, _, _, out = trained
    loaded = exported.load(out)
    inputs = {b: (observations(cfg, b, 1), loaded.initial_state(b), jnp.zeros((b,), bool)) for b in (2, 3)}
    compiles = []
    listener = lambda event, *_, **__: compiles.append(event) if event == BACKEND_COMPILE_EVENT else None
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        counts = []
        for b in (2, 2, 3, 2):
            obs, state, flag = inputs[b]
            _, _, state = loaded.step(obs, state, flag, flag)
            loaded.step(obs, state, flag, flag)  # the state a step returns is accepted as it is
            counts.append(len(compiles))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert counts[0] >= 1 and counts[1] == counts[0] and counts[2] > counts[1] and counts[3] == counts[2]
    assert loaded.compiled_batch_sizes == [2, 3]


@pytest.mark.slow
def test_altered_or_missing_artefacts_are_refused(trained, tmp_path):
    import shutil

    _, _, _, _, out = trained
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    params = copy / "params.npz"
    params.write_bytes(params.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(exported.ExportError, match="altered"):
        exported.load(copy)
    params.unlink()
    with pytest.raises(exported.ExportError, match="missing"):
        exported.load(copy)
    (copy / "manifest.json").write_text("{}")
    with pytest.raises(exported.ExportError, match="unknown export format"):
        exported.load(copy)
    with pytest.raises(exported.ExportError, match="not an export directory"):
        exported.load(tmp_path)


def test_export_of_a_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert export_main(["--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "e")]) == 2
    assert "does not exist" in capsys.readouterr().err
