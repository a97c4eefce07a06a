"""The parallel-in-time replay equals the step-by-step replay; the memory tables equal step_memory."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.acting import memory_tables, replay
from memonav_jax.acting.actor import StepRecord
from memonav_jax.agent import memory as graph_memory
from memonav_jax.agent import policy
from memonav_jax.agent.agent_config import ABLATIONS, ablation_config, variant_config
from memonav_jax.agent.observation import EmbeddedObservation

SMALL = dict(embed_dim=16, hidden=16, capacity=4, vis_base_width=4, loc_base_width=4, ffn=16, heads=2,
             action_embed=4, max_degree=3, vis_blocks=(1, 1, 1, 1), time_table=64, forget_fraction=0.5,
             graph_layers=2)
STEPS, ENVS, WARMUP, PLACES = 28, 3, 6, 7  # 7 places in a 4-slot memory: overflow


def _records(key, steps: int, dim: int, first_is_start: bool) -> StepRecord:
    """A segment (steps, ENVS): F_loc embeddings near PLACES places (revisits and overflow), episode
    starts inside the segment, goal changes, random actions."""
    k_place, k_which, k_noise, k_start, k_goal, k_action = jax.random.split(key, 6)
    places = jax.random.normal(k_place, (PLACES, dim))
    which = jax.random.randint(k_which, (steps, ENVS), 0, PLACES)
    loc = places[which] + 0.1 * jax.random.normal(k_noise, (steps, ENVS, dim))
    episode_start = jax.random.uniform(k_start, (steps, ENVS)) < 0.12
    episode_start = episode_start.at[0].set(first_is_start)
    zeros = jnp.zeros((steps, ENVS), jnp.float32)
    ints = jnp.zeros((steps, ENVS), jnp.int32)
    return StepRecord(
        episode=ints, goal_index=ints, step=ints, pose=jnp.zeros((steps, ENVS, 3)), loc=loc,
        episode_start=episode_start, goal_changed=(jax.random.uniform(k_goal, (steps, ENVS)) < 0.1) & ~episode_start,
        action=jax.random.randint(k_action, (steps, ENVS), 0, 4), log_prob=zeros, value=zeros, reward=zeros,
        done=zeros.astype(bool), have_been=zeros, target_score=zeros)


def _embeddings(key, steps: int, dim: int, goal_locs=None) -> EmbeddedObservation:
    """Random F_vis embeddings (steps, ENVS, dim) of the current and goal panoramas, with goal_locs."""
    k_frame, k_goal = jax.random.split(key)
    return EmbeddedObservation(embedding=jax.random.normal(k_frame, (steps, ENVS, dim)),
                               goal_embedding=jax.random.normal(k_goal, (steps, ENVS, dim)), goal_loc=goal_locs)


def _goal_locs(cfg, key, records: StepRecord):
    """(T, B, D) goal F_loc embeddings near the segment's own embeddings (goal_match), else None."""
    if not cfg.goal_match:
        return None
    return records.loc[::-1] + 0.5 * jax.random.normal(key, records.loc.shape)


def _mid_episode_start(cfg, variables, key) -> policy.AgentState:
    """The agent state after WARMUP acting steps, forgetting as at evaluation (flags both replays must ignore)."""
    records = _records(jax.random.fold_in(key, 1), WARMUP, cfg.embed_dim, first_is_start=True)
    obs = _embeddings(jax.random.fold_in(key, 2), WARMUP, cfg.embed_dim,
                      _goal_locs(cfg, jax.random.fold_in(key, 8), records))

    def act(state, xs):
        rec, step_obs, k = xs
        _, state = policy.agent_step(variables, state, step_obs, rec.loc, rec.episode_start, rec.goal_changed, cfg,
                                     k, train=False)
        return state.replace(prev_action=rec.action), None

    keys = jax.random.split(key, WARMUP)
    run = jax.jit(lambda xs: jax.lax.scan(act, policy.initial_agent_state(cfg, ENVS), xs)[0])
    return run((records, obs, keys))


# One model per input the replay rebuilds from its tables: each LTM that is not recurrent
# (embedding, none in VGM's map, the STM mean, excluded from the decoders), no memory (cnnlstm),
# goal_match's similarity rows.  The ablations that only swap the working-memory network (gcn_wm,
# dense GATv2) run that network per step under vmap and scan alike (tests/agent/test_graph.py
# checks the networks), so MemoNav without its LTM is VGM's case here (ltm none) with GATv2.
PARALLEL_CONFIGS = {
    "memonav": variant_config("memonav", **SMALL),
    "vgm": variant_config("vgm", **SMALL),
    "cnnlstm": variant_config("cnnlstm", **SMALL),
    "mean_stm": ablation_config("mean_stm", **SMALL),
    "ltm_excluded": ablation_config("ltm_excluded", **SMALL),
    "goal_match": variant_config("memonav", goal_match=True, **SMALL),
}


def _replay_pair(cfg, train: bool):
    key = jax.random.PRNGKey(7)
    variables = jax.jit(policy.init_params, static_argnums=(0, 2))(cfg, jax.random.PRNGKey(0), (8, 32))
    start = _mid_episode_start(cfg, variables, key)
    records = _records(jax.random.fold_in(key, 3), STEPS, cfg.embed_dim, first_is_start=False)
    obs = _embeddings(jax.random.fold_in(key, 4), STEPS, cfg.embed_dim,
                      _goal_locs(cfg, jax.random.fold_in(key, 9), records))
    weights = jax.random.normal(jax.random.fold_in(key, 5), (STEPS, ENVS, 4 + 3))
    k_replay = jax.random.fold_in(key, 6)

    def loss_and_out(fn, params):
        v = {**variables, "params": params}
        out = fn(cfg, v, start, records, obs, k_replay, train, True)
        scalars = jnp.stack([out.value, out.have_been_logit, out.distance_logit], -1)
        loss = (out.logits * weights[..., :4]).sum() + (scalars * weights[..., 4:]).sum() + out.goal_attention.sum()
        return loss, out

    grad = lambda fn: jax.jit(jax.grad(lambda p: loss_and_out(fn, p), has_aux=True))(variables["params"])
    return grad(replay.parallel_replay), grad(replay.scan_replay)


@pytest.mark.slow  # compiling both replays and their gradients takes a minute or more on CPU
@pytest.mark.parametrize("name", list(PARALLEL_CONFIGS))
def test_parallel_replay_equals_scan_replay(name):
    cfg = PARALLEL_CONFIGS[name]
    assert replay.replay_mode(cfg, train=True) == "parallel"
    (grads_p, out_p), (grads_s, out_s) = _replay_pair(cfg, train=True)
    for field in ("logits", "value", "have_been_logit", "distance_logit", "goal_attention", "ltm_out"):
        np.testing.assert_allclose(getattr(out_p, field), getattr(out_s, field), rtol=1e-4, atol=1e-5,
                                   err_msg=field)
    if cfg.has_map:
        assert float(jnp.abs(out_s.goal_attention).sum()) > 0  # the attention compared is not all zeros
    if cfg.goal_match:  # the similarity rows (s_node of goal fusion, s_cur of policy fusion) are trained
        d = cfg.embed_dim
        assert float(jnp.abs(grads_s["goal_fusion"]["dense0"]["kernel"][d]).max()) > 0
        assert float(jnp.abs(grads_s["fusion"]["dense0"]["kernel"][3 * d]).max()) > 0
    flat_p, flat_s = jax.tree_util.tree_leaves_with_path(grads_p), jax.tree_util.tree_leaves(grads_s)
    assert len(flat_p) == len(flat_s)
    for (path, gp), gs in zip(flat_p, flat_s):
        np.testing.assert_allclose(gp, gs, rtol=2e-4, atol=2e-5, err_msg=jax.tree_util.keystr(path))


@pytest.mark.slow
def test_tables_equal_step_memory_from_a_mid_episode_start():
    cfg = variant_config("memonav", **SMALL)
    variables = jax.jit(policy.init_params, static_argnums=(0, 2))(cfg, jax.random.PRNGKey(0), (8, 32))
    start = _mid_episode_start(cfg, variables, jax.random.PRNGKey(3))
    assert bool(start.memory.forgotten.any()) and bool(start.memory.valid.any())
    records = _records(jax.random.PRNGKey(4), STEPS, cfg.embed_dim, first_is_start=False)
    tables = memory_tables.build_tables(start.memory, start.step, records.loc, records.episode_start,
                                        records.goal_changed, cfg.memory_config())
    sources = memory_tables.segment_sources(start.memory, records.loc)
    memory, step, kinds = start.memory, start.step, []
    update = jax.jit(jax.vmap(graph_memory.step_memory, in_axes=(0, 0, 0, 0, 0, None)), static_argnums=5)
    for t in range(STEPS):
        step = jnp.where(records.episode_start[t], 0, step + 1)
        memory, loc = update(memory, records.loc[t], step, records.episode_start[t], records.goal_changed[t],
                             cfg.memory_config())
        kinds.append(np.asarray(loc.kind))
        table = jax.tree_util.tree_map(lambda x: x[t], tables)
        np.testing.assert_array_equal(table.step, step)
        for got, want in zip(jax.tree_util.tree_leaves(memory_tables.memory_at(table, sources)),
                             jax.tree_util.tree_leaves(memory)):
            np.testing.assert_array_equal(got, want)
    seen = set(np.concatenate(kinds).tolist())
    assert {graph_memory.KIND_STAY, graph_memory.KIND_REVISIT, graph_memory.KIND_REPLACED,
            graph_memory.KIND_START} <= seen


SCAN_ONLY = {"recurrent_ltm", "random_node"}


@pytest.mark.parametrize("name", ABLATIONS)
def test_replay_mode_follows_the_design(name):
    cfg = ablation_config(name, **SMALL)
    assert replay.replay_mode(cfg, train=True) == ("scan" if name in SCAN_ONLY else "parallel")
    assert replay.replay_mode(cfg.replace(replay="scan"), train=True) == "scan"
    forgets = cfg.forgetting
    assert replay.replay_mode(cfg, train=False) == ("scan" if forgets or name in SCAN_ONLY else "parallel")
    if forgets:
        assert replay.replay_mode(cfg.replace(train_forgetting=True), train=True) == "scan"


def test_replay_mode_of_the_variants():
    for name in ("memonav", "vgm", "cnnlstm"):
        assert replay.replay_mode(variant_config(name), train=True) == "parallel"
    assert replay.replay_mode(variant_config("cnnlstm"), train=False) == "parallel"
    assert replay.replay_mode(variant_config("vgm"), train=False) == "parallel"
    with pytest.raises(ValueError, match="scan"):
        replay.parallel_replay(ablation_config("recurrent_ltm", **SMALL), {}, None, None, None, None, None)


def test_frame_windows_are_the_shifted_stack():
    frames, hidden = 3, 2
    start = jnp.arange(ENVS * frames * hidden, dtype=jnp.float32).reshape(ENVS, frames, hidden) + 100
    projected = jnp.arange(STEPS * ENVS * hidden, dtype=jnp.float32).reshape(STEPS, ENVS, hidden)
    starts = jax.random.uniform(jax.random.PRNGKey(0), (STEPS, ENVS)) < 0.2
    windows = replay.frame_windows(start, projected, starts)
    stack = start
    for t in range(STEPS):
        stack = jnp.where(starts[t][:, None, None], 0.0, stack)
        stack = jnp.concatenate([stack[:, 1:], projected[t][:, None]], axis=1)
        np.testing.assert_array_equal(windows[t], stack)


def test_chunk_steps_is_the_largest_divisor_within_the_chunk():
    for steps in range(1, 130):
        for batch in (1, 3, 4, 256):
            n = replay.chunk_steps(steps, batch, per_chunk=2048)
            assert steps % n == 0 and (n == 1 or n * batch <= 2048)
            assert not any(steps % m == 0 and m * batch <= 2048 for m in range(n + 1, steps + 1))
    assert replay.chunk_steps(100, 256, per_chunk=2048) == 5  # not 8, which leaves a remainder of 4


@pytest.mark.slow
def test_a_chunked_map_branch_is_traced_once_and_equals_one_chunk(monkeypatch):
    cfg = PARALLEL_CONFIGS["memonav"]
    key = jax.random.PRNGKey(7)
    variables = jax.jit(policy.init_params, static_argnums=(0, 2))(cfg, jax.random.PRNGKey(0), (8, 32))
    start = policy.initial_agent_state(cfg, ENVS)
    records = _records(jax.random.fold_in(key, 3), STEPS, cfg.embed_dim, first_is_start=True)
    obs = _embeddings(jax.random.fold_in(key, 4), STEPS, cfg.embed_dim)
    run = lambda: jax.jit(lambda: replay.parallel_replay(cfg, variables, start, records, obs, key, True, False))()
    whole = run()
    traced = []
    map_features = replay.MemoNavNet.map_features
    monkeypatch.setattr(replay.MemoNavNet, "map_features", lambda *a, **k: traced.append(1) or map_features(*a, **k))
    monkeypatch.setattr(replay, "STEPS_PER_CHUNK", 3 * ENVS)  # chunks of 2 steps: 3 would leave a remainder
    chunked = run()
    assert len(traced) == 1
    for field in ("logits", "value", "goal_attention"):
        np.testing.assert_allclose(getattr(chunked, field), getattr(whole, field), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_hidden_previous_actions_are_the_same_in_both_replays_and_only_from_their_step_on():
    """bc/dagger.prev_action_dropout: a hidden step is fed NO_ACTION in both replays alike; the steps
    before the first hidden one are untouched, the hidden one changes."""
    cfg = PARALLEL_CONFIGS["memonav"]
    key = jax.random.PRNGKey(7)
    variables = jax.jit(policy.init_params, static_argnums=(0, 2))(cfg, jax.random.PRNGKey(0), (8, 32))
    start = _mid_episode_start(cfg, variables, key)
    records = _records(jax.random.fold_in(key, 3), STEPS, cfg.embed_dim, first_is_start=False)
    records = records.replace(episode_start=records.episode_start.at[:12].set(False))
    obs = _embeddings(jax.random.fold_in(key, 4), STEPS, cfg.embed_dim)
    first_hidden = 10
    hidden = (jax.random.uniform(jax.random.fold_in(key, 5), (STEPS, ENVS)) < 0.3).at[:first_hidden].set(False)
    hidden = hidden.at[first_hidden].set(True)
    records = records.replace(action=records.action.at[first_hidden - 1].set(1))  # FORWARD, not NO_ACTION
    run = jax.jit(lambda fn, drop: fn(cfg, variables, start, records, obs, jax.random.PRNGKey(1), True, False,
                                      drop).logits, static_argnums=0)
    plain, parallel, scan = (run(replay.parallel_replay, None), run(replay.parallel_replay, hidden),
                             run(replay.scan_replay, hidden))
    np.testing.assert_allclose(parallel, scan, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(parallel[:first_hidden], plain[:first_hidden])
    assert float(jnp.abs(parallel[first_hidden] - plain[first_hidden]).max()) > 1e-6


def test_hide_previous_actions():
    prev = jnp.array([[0, 1], [2, 3]], jnp.int32)
    hidden = jnp.array([[True, False], [False, True]])
    np.testing.assert_array_equal(replay.hide_previous_actions(prev, hidden), [[policy.NO_ACTION, 1], [2, policy.NO_ACTION]])
    assert replay.hide_previous_actions(prev, None) is prev
