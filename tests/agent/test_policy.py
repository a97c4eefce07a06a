"""Policy assembly: shapes of every variant and ablation, masking of padded / forgotten slots,
jit + batch, scanned steps with episode resets, forgetting one step late, recurrent LTM reset,
retrace guard, gradients, neighbour-list GATv2 vs dense, parameter counts at paper sizes, goal_match inputs."""

import functools

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.agent import memory as mm
from memonav_jax.agent import policy
from memonav_jax.agent.agent_config import ABLATIONS, AgentConfig, ablation_config, variant_config
from memonav_jax.agent.decoders import AttentionDecoder
from memonav_jax.agent.direction_head import DirectionHead
from memonav_jax.agent.encoders import VisualEncoder
from memonav_jax.agent.graph import GATv2, sinusoidal_time_encoding, with_global_node
from memonav_jax.agent.observation import ImageObservation, Panorama

OBS = (16, 63)
B = 2
SMALL = dict(embed_dim=16, hidden=16, capacity=8, vis_base_width=4, loc_base_width=4, heads=2,
             ffn=32, action_embed=8, max_degree=3, frames=3, vis_blocks=(1,))
STEP_TIME = 10
VALID, FORGOTTEN = 6, (1, 4)  # slots 0..5 hold nodes, 1 and 4 forgotten, 6..7 padded
FAST_COMPILE = {"xla_backend_optimization_level": 0}  # halves CPU compile time; tiny programs


def small(name: str, **over) -> AgentConfig:
    """Small config of a variant or ablation name (variants first; "bf16" = MemoNav in bfloat16)."""
    if name == "bf16":
        return small("memonav", compute_dtype="bfloat16", **over)
    if name in ("memonav", "vgm", "cnnlstm"):
        return variant_config(name, **{**SMALL, **over})
    return ablation_config(name, **{**SMALL, **over})


MASK_CONFIGS = {
    "full": small("full"),
    "full_dense": small("full", graph_impl="dense"),
    "full_wide": small("full", max_degree=8),
    "gcn_wm": small("gcn_wm"),
    "random_node": small("random_node"),
    "mean_stm": small("mean_stm"),
    "recurrent_excluded": small("recurrent_ltm", ltm_in_wm=False),  # two paths in one config
    "vgm": small("vgm"),
}


def random_obs(seed, lead=(B,)):
    """An ImageObservation of random panoramas with leading axes `lead` (numpy-built: no compiles)."""
    rng = np.random.default_rng(seed)
    rgb = lambda: jnp.asarray(rng.integers(0, 256, (*lead, *OBS, 3), dtype=np.uint8))
    depth = lambda: jnp.asarray(rng.uniform(size=(*lead, *OBS, 1)).astype(np.float32))
    current_rgb, current_depth, goal_rgb, goal_depth = rgb(), depth(), rgb(), depth()
    return ImageObservation(current=Panorama(current_rgb, current_depth), goal=Panorama(goal_rgb, goal_depth))


def random_units(seed, shape):
    x = np.random.default_rng(seed).normal(size=shape).astype(np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def random_symmetric(rng, shape):
    a = rng.uniform(size=shape) < 0.5
    return (a | np.swapaxes(a, -1, -2)) & ~np.eye(shape[-1], dtype=bool)


def filled_state(cfg, seed):
    """A state whose memory has VALID nodes (FORGOTTEN among them) and random LTM / LSTM."""
    rng = np.random.default_rng(seed)
    m, d = cfg.capacity, cfg.embed_dim
    valid = np.broadcast_to(np.arange(m) < VALID, (B, m))
    forgotten = np.broadcast_to(np.isin(np.arange(m), FORGOTTEN), (B, m))
    adjacency = random_symmetric(rng, (B, m, m)) & valid[:, :, None] & valid[:, None, :]
    memory = mm.GraphMemory(
        features=jnp.asarray(np.where(valid[..., None], random_units(seed, (B, m, d)), 0.0), jnp.float32),
        valid=jnp.asarray(valid), adjacency=jnp.asarray(adjacency),
        last_visit=jnp.asarray(np.where(valid, rng.integers(0, STEP_TIME + 1, (B, m)), 0), jnp.int32),
        current=jnp.full((B,), VALID - 1, jnp.int32), forgotten=jnp.asarray(forgotten))
    state = policy.initial_agent_state(cfg, B)
    normal = lambda shape: jnp.asarray(rng.normal(size=shape), jnp.float32)
    return state.replace(
        memory=memory, step=jnp.full((B,), STEP_TIME, jnp.int32), prev_action=jnp.array([1, 3], jnp.int32),
        lstm_h=normal(state.lstm_h.shape), lstm_c=normal(state.lstm_c.shape), ltm=normal((B, d)))


def scramble_hidden_slots(state, seed):
    """New random features, times and edges on every padded or forgotten slot."""
    rng, mem = np.random.default_rng(seed), state.memory
    hidden = np.asarray(~mem.valid | mem.forgotten)
    features = np.where(hidden[..., None], 5.0 * rng.normal(size=mem.features.shape), mem.features)
    last_visit = np.where(hidden, rng.integers(-50, 600, hidden.shape), mem.last_visit)
    touched = hidden[:, :, None] | hidden[:, None, :]
    adjacency = np.where(touched, random_symmetric(rng, mem.adjacency.shape), mem.adjacency)
    return state.replace(memory=mem.replace(features=jnp.asarray(features, jnp.float32),
                                            last_visit=jnp.asarray(last_visit, jnp.int32),
                                            adjacency=jnp.asarray(adjacency)))


def assert_trees_equal(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@functools.lru_cache(maxsize=None)
def variables_of(cfg: AgentConfig):
    """Random variables of init_params' structure, filled by numpy (compiling the real
    initialisers costs seconds per config; `test_real_initialisation` covers them once)."""
    shapes = jax.eval_shape(lambda k: policy.init_params(cfg, k, OBS), jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        if "batch_stats" in name:
            return jnp.zeros(leaf.shape, leaf.dtype)
        noise = rng.normal(size=leaf.shape).astype(np.float32)
        if leaf.ndim >= 2:
            return jnp.asarray(noise / np.sqrt(np.prod(leaf.shape[:-1])))
        return jnp.asarray(1.0 + 0.1 * noise if "scale" in name else 0.1 * noise)

    return jax.tree_util.tree_map_with_path(fill, shapes)


@functools.lru_cache(maxsize=None)
def eval_apply(cfg: AgentConfig):
    """Jitted eval-mode network call with forgetting on: (variables, obs, state, start) -> out, carry."""
    net = policy.MemoNavNet(cfg)

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def run(variables, obs, state, start):
        return net.apply(variables, obs, state, start, train=False, forgetting=True,
                         rngs={"ltm": jax.random.PRNGKey(7)})

    return run


@chex.assert_max_traces(n=1)
def _guarded_step(variables, state, obs, loc, start, changed, key):
    return policy.agent_step(variables, state, obs, loc, start, changed, MASK_CONFIGS["full"], key)


guarded_step = jax.jit(_guarded_step, compiler_options=FAST_COMPILE)  # B = 2 only


# ---- config ---------------------------------------------------------------------------------


@pytest.mark.parametrize("bad, message", [
    (dict(variant="transformer"), "variant"),
    (dict(ltm="global"), "ltm"),
    (dict(forget_fraction=1.5), "forget_fraction"),
    (dict(embed_dim=18, heads=4), "divisible"),
    (dict(ltm="none", ltm_in_wm=False), "ltm_in_wm"),
    (dict(forgetting=False, train_forgetting=True), "train_forgetting"),
    (dict(graph_impl="sparse"), "graph_impl"),
    (dict(capacity=0), "capacity"),
])
def test_config_rejects_bad_settings(bad, message):
    with pytest.raises(ValueError, match=message):
        AgentConfig(**bad)


def test_presets_follow_the_paper():
    memonav, vgm = variant_config("memonav"), variant_config("vgm")
    assert (memonav.graph, memonav.ltm, memonav.forgetting) == ("gatv2", "embedding", True)
    assert (vgm.graph, vgm.ltm, vgm.forgetting) == ("gcn", "none", False)
    assert not variant_config("cnnlstm").has_map
    assert ablation_config("ltm_excluded").ltm_is_key is False
    assert ablation_config("gcn_wm").graph == "gcn" and ablation_config("gcn_wm").has_ltm
    assert memonav.forgetting_active(train=False) and not memonav.forgetting_active(train=True)
    with pytest.raises(ValueError, match="Unknown ablation"):
        ablation_config("no_such_row")
    with pytest.raises(ValueError, match="vgm"):
        variant_config("vgm", ltm="embedding")


# ---- shapes ---------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", ("memonav", "vgm", "cnnlstm", "bf16") + ABLATIONS)
def test_output_shapes_of_every_variant_and_ablation(name):
    cfg = small(name)
    variables = jax.eval_shape(lambda k: policy.init_params(cfg, k, OBS), jax.random.PRNGKey(0))
    state = policy.initial_agent_state(cfg, B)
    obs = policy.dummy_observation(B, OBS)
    loc = jnp.zeros((B, cfg.embed_dim))
    flags = jnp.zeros((B,), bool)
    out, new_state = jax.eval_shape(
        lambda v, s, o, l, k: policy.agent_step(v, s, o, l, flags, flags, cfg, k), variables, state, obs, loc,
        jax.random.PRNGKey(1))
    m, d, h = policy.memory_slots(cfg), cfg.embed_dim, cfg.hidden
    assert out.logits.shape == (B, cfg.num_actions)
    assert out.value.shape == out.have_been_logit.shape == out.distance_logit.shape == (B,)
    assert out.goal_attention.shape == (B, m) and out.ltm_out.shape == (B, d)
    assert new_state.lstm_h.shape == new_state.lstm_c.shape == (B, cfg.lstm_layers, h)
    assert new_state.frames.shape == (B, cfg.frames, h) and new_state.memory.features.shape == (B, m, d)
    assert jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), new_state) == \
        jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), state)
    params = variables["params"]
    assert ("ltm_token" in params) == (cfg.has_map and cfg.ltm == "embedding")
    assert ("graph" in params) == cfg.has_map and ("frame_condenser" in params) == (not cfg.has_map)


# ---- masking --------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MASK_CONFIGS))
def test_padded_and_forgotten_slots_have_no_influence(name):
    cfg = MASK_CONFIGS[name]
    run, variables = eval_apply(cfg), variables_of(cfg)
    obs, state = random_obs(1), filled_state(cfg, 2)
    start = jnp.zeros((B,), bool)
    reference = run(variables, obs, state, start)
    assert_trees_equal(reference, run(variables, obs, scramble_hidden_slots(state, 3), start))
    attention = np.asarray(reference[0].goal_attention)
    assert (attention[:, list(FORGOTTEN)] == 0).all() and (attention[:, VALID:] == 0).all()
    assert (attention[:, [0, 2, 3, 5]] > 0).all()
    mem = state.memory  # a retained node's feature and visit time must matter
    for retained_change in (mem.replace(features=mem.features.at[:, 2].multiply(-1.0)),
                            mem.replace(last_visit=mem.last_visit.at[:, 2].add(-3))):
        changed = run(variables, obs, state.replace(memory=retained_change), start)
        assert not np.array_equal(np.asarray(changed[0].logits), np.asarray(reference[0].logits))


def test_neighbour_lists_equal_dense_gatv2_when_wide_enough():
    wide, dense = small("full", max_degree=8), MASK_CONFIGS["full_dense"]
    obs, state = random_obs(1), filled_state(wide, 2)
    start = jnp.zeros((B,), bool)
    got = eval_apply(wide)(variables_of(wide), obs, state, start)
    want = eval_apply(dense)(variables_of(dense), obs, state, start)
    for x, y in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5)
    narrow = eval_apply(MASK_CONFIGS["full"])(variables_of(MASK_CONFIGS["full"]), obs, state, start)
    assert not np.allclose(narrow[0].ltm_out, want[0].ltm_out, atol=1e-6)  # K=3 truncates


@functools.partial(jax.jit, static_argnames="cfg", compiler_options=FAST_COMPILE)
def hand_assembled_memonav(variables, obs, state, cfg):
    """MemoNav with a dense GATv2, wired by hand from the parts (paper Alg. 1, REFERENCE §5–§8)."""
    p, d = variables["params"], cfg.embed_dim
    vis = {"params": p["visual_encoder"], "batch_stats": variables["batch_stats"]["visual_encoder"]}
    encoder = VisualEncoder(cfg.vis_base_width, d, cfg.vis_blocks)
    e_cur = encoder.apply(vis, obs.current.rgb, obs.current.depth)
    e_goal = encoder.apply(vis, obs.goal.rgb, obs.goal.depth)
    mem = state.memory
    keep = mem.valid & ~mem.forgotten
    time_code = sinusoidal_time_encoding(state.step[:, None] - mem.last_visit, d, cfg.time_table)
    goal = jnp.repeat(e_goal[:, None], cfg.capacity, axis=1)
    stm = policy.MLP((d, d)).apply({"params": p["goal_fusion"]},
                                   jnp.concatenate([mem.features + time_code, goal], -1))
    ltm = jnp.broadcast_to(p["ltm_token"], (B, d))
    graph_in = with_global_node(stm, mem.adjacency & keep[:, :, None] & keep[:, None, :], keep, ltm)
    wm = GATv2(d, cfg.graph_layers, cfg.dropout, impl="dense").apply({"params": p["graph"]}, *graph_in)
    keys = jnp.concatenate([wm[:, -1:], wm[:, :-1] + time_code], axis=1)
    key_mask = jnp.concatenate([jnp.ones((B, 1), bool), keep], axis=1)
    decoder = AttentionDecoder(d, cfg.heads, cfg.ffn, cfg.dropout)
    f_goal, attention = decoder.apply({"params": p["goal_decoder"]}, e_goal, keys, key_mask)
    f_cur, _ = decoder.apply({"params": p["cur_decoder"]}, e_cur, keys, key_mask)
    x = policy.MLP((2 * d, cfg.hidden), final_relu=True).apply(
        {"params": p["fusion"]}, jnp.concatenate([f_cur, f_goal, e_cur], -1))
    x = jnp.concatenate([x, p["action_embedding"]["embedding"][state.prev_action + 1]], -1)
    for layer in range(cfg.lstm_layers):
        cell = nn.OptimizedLSTMCell(cfg.hidden)
        carry = (state.lstm_c[:, layer], state.lstm_h[:, layer])
        _, x = cell.apply({"params": p[f"lstm_{layer}"]}, carry, x)
    dense = lambda name, y: y @ p[name]["kernel"] + p[name]["bias"]
    head = lambda name, y: policy.MLP((d, 1)).apply({"params": p[name]}, y)[:, 0]
    return dict(logits=dense("actor", x), value=dense("critic", x)[:, 0], goal_attention=attention[:, 1:],
                have_been_logit=head("have_been_head", f_cur), ltm_out=wm[:, -1],
                distance_logit=head("distance_head", jnp.concatenate([f_cur, f_goal], -1)))


def test_mlp_with_a_shared_input_equals_the_concatenated_call():
    mlp = policy.MLP((16, 8))
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 5, 12))
    shared = jax.random.normal(jax.random.PRNGKey(2), (3, 4))
    full = jnp.concatenate([x, jnp.broadcast_to(shared[:, None], (3, 5, 4))], -1)
    params = mlp.init(jax.random.PRNGKey(0), full)
    chex.assert_trees_all_equal(params, mlp.init(jax.random.PRNGKey(0), x, shared=shared))
    np.testing.assert_allclose(mlp.apply(params, x, shared=shared), mlp.apply(params, full), rtol=1e-5, atol=1e-6)


def test_mlp_with_scalar_columns_equals_the_concatenated_call():
    """The goal_match similarities enter as scalar columns: same parameters and outputs as the
    concatenation, with or without a shared input after them."""
    mlp = policy.MLP((16, 8))
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 5, 12))
    scalars = jax.random.normal(jax.random.PRNGKey(3), (3, 5, 2))
    shared = jax.random.normal(jax.random.PRNGKey(2), (3, 4))
    for given in ({"scalars": scalars}, {"scalars": scalars, "shared": shared}):
        parts = [x, scalars] + ([jnp.broadcast_to(shared[:, None], (3, 5, 4))] if "shared" in given else [])
        full = jnp.concatenate(parts, -1)
        params = mlp.init(jax.random.PRNGKey(0), x, **given)
        chex.assert_trees_all_equal_shapes(params, mlp.init(jax.random.PRNGKey(0), full))
        np.testing.assert_allclose(mlp.apply(params, x, **given), mlp.apply(params, full), rtol=1e-5, atol=1e-5)


def test_scalar_columns_start_at_unit_scale_and_the_rest_as_before():
    """A goal_match cosine is one column beside D feature columns: its kernel rows start as those of
    a Dense layer of its own (std 1/√S), so it sways the layer from the first update; the feature
    rows, and every kernel of an MLP without scalars, keep LeCun's std 1/√fan_in."""
    rows, num_scalars, shared_rows, width = 1536, 1, 512, 1024
    x = jnp.zeros((2, 3, rows))
    params = policy.MLP((width,)).init(jax.random.PRNGKey(0), x, shared=jnp.zeros((2, shared_rows)),
                                       scalars=jnp.zeros((2, 3, num_scalars)))
    kernel = np.asarray(params["params"]["dense0"]["kernel"])
    fan_in = rows + num_scalars + shared_rows
    np.testing.assert_allclose(kernel[:rows].std(), 1 / np.sqrt(fan_in), rtol=0.05)
    np.testing.assert_allclose(kernel[rows + num_scalars:].std(), 1 / np.sqrt(fan_in), rtol=0.05)
    np.testing.assert_allclose(kernel[rows:rows + num_scalars].std(), 1 / np.sqrt(num_scalars), rtol=0.1)
    without = policy.MLP((width,)).init(jax.random.PRNGKey(0), x, shared=jnp.zeros((2, shared_rows)))
    concatenated = policy.MLP((width,)).init(jax.random.PRNGKey(0), jnp.zeros((2, 3, rows + shared_rows)))
    chex.assert_trees_all_equal(without, concatenated)  # the paper model's initialisation is untouched


def test_network_equals_the_pipeline_assembled_by_hand():
    cfg = MASK_CONFIGS["full_dense"]
    variables, obs, state = variables_of(cfg), random_obs(1), filled_state(cfg, 2)
    out, _ = eval_apply(cfg)(variables, obs, state, jnp.zeros((B,), bool))
    want = hand_assembled_memonav(variables, obs, state, cfg)
    for name, value in want.items():
        np.testing.assert_allclose(getattr(out, name), value, rtol=2e-5, atol=2e-6, err_msg=name)


def test_recurrent_ltm_is_zeroed_at_episode_start():
    cfg = MASK_CONFIGS["recurrent_excluded"]
    run, variables = eval_apply(cfg), variables_of(cfg)
    obs, state = random_obs(1), filled_state(cfg, 2)
    zero_ltm = state.replace(ltm=jnp.zeros_like(state.ltm))
    start = jnp.ones((B,), bool)
    assert_trees_equal(run(variables, obs, state, start), run(variables, obs, zero_ltm, start))
    carried, fresh = run(variables, obs, state, ~start)[0], run(variables, obs, zero_ltm, ~start)[0]
    assert not np.allclose(carried.ltm_out, fresh.ltm_out)


# ---- steps ----------------------------------------------------------------------------------


@pytest.mark.slow
def test_jitted_batch_step_keeps_envs_apart():
    """Swapping the two envs swaps every result; changing env 0's inputs leaves env 1's alone."""
    cfg = MASK_CONFIGS["full"]
    variables, state = variables_of(cfg), filled_state(cfg, 2)
    obs = random_obs(1)
    loc = jnp.asarray(random_units(4, (B, cfg.embed_dim)))
    start, changed = jnp.array([False, True]), jnp.array([True, False])
    key = jax.random.PRNGKey(5)
    result = guarded_step(variables, state, obs, loc, start, changed, key)
    swap = lambda tree: jax.tree_util.tree_map(lambda x: x[::-1], tree)
    swapped = guarded_step(variables, swap(state), swap(obs), loc[::-1], start[::-1], changed[::-1], key)
    for x, y in zip(jax.tree_util.tree_leaves(swap(result)), jax.tree_util.tree_leaves(swapped)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    other_obs = jax.tree_util.tree_map(lambda a, b: a.at[0].set(b[0]), obs, random_obs(9))
    other = guarded_step(variables, state, other_obs, loc.at[0].set(loc[1]), start, changed, key)
    env = lambda tree, i: jax.tree_util.tree_map(lambda x: x[i], tree)
    assert_trees_equal(env(result, 1), env(other, 1))
    assert not np.array_equal(result[0].logits[0], other[0].logits[0])
    out, new = result
    np.testing.assert_array_equal(new.step, [STEP_TIME + 1, 0])
    assert int(new.memory.valid[1].sum()) == 1  # the episode start cleared env 1's map
    assert int(new.memory.forgotten[0].sum()) == 1  # goal change restored {1, 4}; ⌊0.2·N⌋ = 1 again
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(out))


T = 7
RESET_AT = 3


@functools.lru_cache(maxsize=None)
def scanned_rollout(cfg: AgentConfig):
    """Jitted T-step scan of agent_step (eval mode; the executed actions are given, (T, B))."""

    def rollout(variables, obs_seq, loc_seq, start_seq, action_seq):
        def body(state, xs):
            obs, loc, start, action = xs
            out, new = policy.agent_step(variables, state, obs, loc, start, jnp.zeros_like(start), cfg,
                                         jax.random.PRNGKey(0))
            new = new.replace(prev_action=action)
            return new, (out, new)

        xs = (obs_seq, loc_seq, start_seq, action_seq)
        return jax.lax.scan(body, policy.initial_agent_state(cfg, B), xs)[1]

    return jax.jit(rollout, compiler_options=FAST_COMPILE)


def sequences(cfg, seed):
    """T steps of random observations (T, B, ...), F_loc embeddings (T, B, D), actions (T, B)."""
    actions = np.random.default_rng(seed).integers(0, cfg.num_actions, (T, B)).astype(np.int32)
    return random_obs(seed, lead=(T, B)), random_units(seed + 100, (T, B, cfg.embed_dim)), jnp.asarray(actions)


def first_steps(resets=()):
    """(T, B) episode-start flags: every env starts at step 0; env 0 again at each of `resets`."""
    starts = np.zeros((T, B), bool)
    starts[0] = True
    starts[list(resets), 0] = True
    return jnp.asarray(starts)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["recurrent_ltm", "cnnlstm"])
def test_scanned_steps_with_an_episode_reset(name):
    """Env 0 restarts at RESET_AT: its outputs from there on do not depend on what came before;
    env 1 goes on, and its outputs do depend on its history."""
    cfg = small(name)
    run, variables = scanned_rollout(cfg), variables_of(cfg)
    obs_a, loc_a, act_a = sequences(cfg, 10)
    obs_b, loc_b, _ = sequences(cfg, 11)
    late = np.arange(T) >= RESET_AT
    mix = lambda a, b: jnp.asarray(np.where(late.reshape((T,) + (1,) * (a.ndim - 1)), a, b))
    obs_b = jax.tree_util.tree_map(mix, obs_a, obs_b)  # both envs: same late inputs, other history
    loc_b = mix(loc_a, loc_b)
    act_b = mix(act_a, (act_a + 1) % cfg.num_actions)  # the action before the reset differs too
    starts = first_steps(resets=(RESET_AT,))
    out_a, states_a = run(variables, obs_a, loc_a, starts, act_a)
    out_b, states_b = run(variables, obs_b, loc_b, starts, act_b)
    env0_late = lambda tree: jax.tree_util.tree_map(lambda x: x[RESET_AT:, 0], tree)
    assert_trees_equal(env0_late(out_a), env0_late(out_b))
    assert_trees_equal(env0_late(states_a), env0_late(states_b))
    assert not np.allclose(out_a.value[RESET_AT:, 1], out_b.value[RESET_AT:, 1], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(states_a.step[:, 0], [0, 1, 2, 0, 1, 2, 3])
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(out_a))


def test_forgetting_takes_effect_one_step_late():
    cfg = small("recurrent_ltm")
    obs, loc, actions = sequences(cfg, 10)
    starts = first_steps()
    out, states = scanned_rollout(cfg)(variables_of(cfg), obs, loc, starts, actions)
    forgotten, attention = np.asarray(states.memory.forgotten), np.asarray(out.goal_attention)
    nodes = np.asarray(states.memory.valid).sum(-1)
    np.testing.assert_array_equal(forgotten.sum(-1), np.floor(0.2 * nodes + 1e-4))  # new node each step
    newly = forgotten[1:] & ~forgotten[:-1]
    assert newly.any()
    assert (attention[1:][newly] > 0).all(), "a node forgotten at step t was still attended at t"
    assert (attention[1:][forgotten[:-1]] == 0).all(), "a node forgotten at t-1 was attended at t"
    # The flags after step t are exactly forget_lowest of this step's attention.
    t = T - 1
    previous = jax.tree_util.tree_map(lambda x: x[t - 1], states.memory)
    expected = update_and_forget(previous, loc[t], states.step[t], starts[t], out.goal_attention[t], cfg)
    np.testing.assert_array_equal(expected.forgotten, forgotten[t])


@functools.partial(jax.jit, static_argnames="cfg", compiler_options=FAST_COMPILE)
def update_and_forget(memory, loc, step, start, attention, cfg):
    updated = policy.update_memory(memory, loc, step, start, jnp.zeros_like(start), cfg)
    return jax.vmap(mm.forget_lowest, in_axes=(0, 0, None))(updated, attention, cfg.forget_fraction)


def test_step_is_not_retraced_across_calls():
    cfg = MASK_CONFIGS["full"]
    variables, state = variables_of(cfg), filled_state(cfg, 2)
    for seed in range(3):  # new values, flags and keys: guarded_step raises on a second trace
        key = jax.random.PRNGKey(seed)
        loc = jnp.asarray(random_units(seed, (B, cfg.embed_dim)))
        flags = jnp.asarray(np.random.default_rng(seed).uniform(size=(2, B)) < 0.5)
        _, state = guarded_step(variables, state, random_obs(seed), loc, flags[0], flags[1], key)
        state = state.replace(prev_action=jnp.full((B,), seed, jnp.int32))


# ---- gradients ------------------------------------------------------------------------------


@pytest.mark.slow
def test_gradient_reaches_visual_encoder_graph_and_ltm():
    cfg = MASK_CONFIGS["full"]
    variables, net = variables_of(cfg), policy.MemoNavNet(cfg)
    obs, state = random_obs(1), filled_state(cfg, 2)

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def grads(params):
        def loss(p):
            out, _ = net.apply({**variables, "params": p}, obs, state, jnp.zeros((B,), bool), train=True,
                               rngs={"dropout": jax.random.PRNGKey(3), "ltm": jax.random.PRNGKey(4)})
            return (jnp.sum(out.logits * jnp.arange(4.0)) + out.value.sum() + out.have_been_logit.sum()
                    + out.distance_logit.sum())
        return jax.grad(loss)(params)

    g = grads(variables["params"])
    norm = lambda tree: float(optax_norm(tree))
    for part in ("visual_encoder", "graph", "ltm_token", "goal_fusion", "goal_decoder", "cur_decoder", "lstm_0"):
        assert norm(g[part]) > 0, part
    for layer in g["graph"].values():
        assert all(norm(leaf) > 0 for leaf in jax.tree_util.tree_leaves(layer))


@pytest.mark.slow
def test_real_initialisation():
    """init_params: zero LTM token, orthogonal LSTM and heads (actor gain 0.01), zero biases."""
    cfg = MASK_CONFIGS["full"]
    init = jax.jit(policy.init_params, static_argnums=(0, 2)).lower(cfg, jax.random.PRNGKey(0), OBS)
    params = init.compile({"xla_backend_optimization_level": 0})(jax.random.PRNGKey(0))["params"]
    np.testing.assert_array_equal(params["ltm_token"], 0.0)
    actor = np.asarray(params["actor"]["kernel"])  # (H, A): orthonormal columns × 0.01
    np.testing.assert_allclose(actor.T @ actor, 1e-4 * np.eye(cfg.num_actions), atol=1e-9)
    np.testing.assert_array_equal(params["actor"]["bias"], 0.0)
    critic = np.asarray(params["critic"]["kernel"])
    np.testing.assert_allclose(critic.T @ critic, [[1.0]], rtol=1e-5)
    for cell in ("lstm_0", "lstm_1"):
        for gate, dense in params[cell].items():
            kernel = np.asarray(dense["kernel"])
            small_side = min(kernel.shape)
            gram = kernel.T @ kernel if kernel.shape[0] >= kernel.shape[1] else kernel @ kernel.T
            np.testing.assert_allclose(gram, np.eye(small_side), atol=1e-5, err_msg=f"{cell}/{gate}")
            if "bias" in dense:
                np.testing.assert_array_equal(dense["bias"], 0.0)


def optax_norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


# ---- parameter counts -----------------------------------------------------------------------


def load_model_summary():
    from tools import model_summary

    return model_summary


def test_parameter_counts_at_paper_sizes():
    summary = load_model_summary()
    counts = summary.parameter_counts(variant_config("memonav"), (64, 252))
    dense = lambda i, o: i * o + o
    assert counts["fusion"] == dense(1536, 1024) + dense(1024, 512)
    assert counts["goal_fusion"] == dense(1024, 512) + dense(512, 512)
    assert counts["lstm"] == 4 * (544 * 512 + dense(512, 512)) + 4 * (512 * 512 + dense(512, 512))
    assert counts["actor"] == dense(512, 4) and counts["critic"] == dense(512, 1)
    assert counts["action_embedding"] == 5 * 32 and counts["ltm_token"] == 512
    assert counts["have_been_head"] == dense(512, 512) + dense(512, 1)
    assert counts["distance_head"] == dense(1024, 512) + dense(512, 1)
    gat_layer = 2 * dense(512, 512) + 512 + 512
    assert counts["graph"] == 3 * gat_layer
    vgm = summary.parameter_counts(variant_config("vgm"), (64, 252))
    assert vgm["graph"] == 3 * dense(512, 512) and "ltm_token" not in vgm
    table = summary.format_table(summary.summary_rows({"memonav": variant_config("memonav")}, (64, 252)))
    assert "visual_encoder" in table and f"{sum(counts.values()) - counts['(batch_stats)']:,}" in table


# ---- goal_match (beyond the paper) ------------------------------------------------------------


def test_goal_match_similarities_of_hand_made_embeddings():
    goal = jnp.array([[2.0, 0.0, 0.0, 0.0]])
    loc = jnp.array([[3.0, 4.0, 0.0, 0.0]])  # cos 0.6, not unit length
    s2 = np.sqrt(0.5)
    nodes = jnp.array([[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [-1.0, 0, 0, 0], [s2, s2, 0, 0], [1.0, 0, 0, 0]]])
    retained = jnp.array([[True, True, True, True, False]])  # the last slot is forgotten or padded
    s_cur, s_node = policy.goal_match_inputs(loc, goal, nodes, retained)
    np.testing.assert_allclose(s_cur, [0.6], atol=1e-6)
    np.testing.assert_allclose(s_node, [[1.0, 0.0, -1.0, s2, 0.0]], atol=1e-6)


def test_goal_match_off_keeps_the_paper_parameter_tree():
    shapes = lambda cfg: jax.tree_util.tree_map(
        lambda x: x.shape, jax.eval_shape(lambda k: policy.init_params(cfg, k, OBS), jax.random.PRNGKey(0)))
    d = SMALL["embed_dim"]
    paper, matched = shapes(small("memonav")), shapes(small("memonav", goal_match=True))
    assert paper["params"]["goal_fusion"]["dense0"]["kernel"] == (2 * d, d)  # [m_i + PE, e_goal]
    assert paper["params"]["fusion"]["dense0"]["kernel"] == (3 * d, 2 * d)  # [f_cur, f_goal, e_cur]
    assert jax.tree_util.tree_structure(paper) == jax.tree_util.tree_structure(matched)
    grown = {jax.tree_util.keystr(path): (a, b) for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(paper, is_leaf=lambda x: isinstance(x, tuple)),
        jax.tree_util.tree_leaves(matched, is_leaf=lambda x: isinstance(x, tuple))) if a != b}
    assert grown == {"['params']['goal_fusion']['dense0']['kernel']": ((2 * d, d), (2 * d + 1, d)),
                     "['params']['fusion']['dense0']['kernel']": ((3 * d, 2 * d), (3 * d + 1, 2 * d))}


def test_goal_in_fusion_grows_only_the_fusion_input_and_is_refused_for_cnnlstm():
    shapes = lambda cfg: jax.tree_util.tree_map(
        lambda x: x.shape, jax.eval_shape(lambda k: policy.init_params(cfg, k, OBS), jax.random.PRNGKey(0)))
    d = SMALL["embed_dim"]
    paper, fused = shapes(small("memonav")), shapes(small("memonav", goal_in_fusion=True))
    grown = {jax.tree_util.keystr(path): (a, b) for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(paper, is_leaf=lambda x: isinstance(x, tuple)),
        jax.tree_util.tree_leaves(fused, is_leaf=lambda x: isinstance(x, tuple))) if a != b}
    assert grown == {"['params']['fusion']['dense0']['kernel']": ((3 * d, 2 * d), (4 * d, 2 * d))}
    with pytest.raises(ValueError, match="goal_in_fusion"):
        small("cnnlstm", goal_in_fusion=True)


def test_goal_in_fusion_reads_e_goal_through_the_fusion_rows_it_adds():
    """With the fusion kernel's e_goal rows zeroed the output is the paper model's on the same weights."""
    cfg, d = small("memonav", goal_in_fusion=True), SMALL["embed_dim"]
    variables, state, obs = variables_of(cfg), filled_state(cfg, 3), random_obs(5)
    loc = jnp.asarray(random_units(6, (B, cfg.embed_dim)))

    def logits(config, variables):
        return policy.MemoNavNet(config).apply(variables, obs, state, jnp.zeros(B, bool), forgetting=True,
                                               loc_embedding=loc, rngs={"ltm": jax.random.PRNGKey(0)})[0].logits

    def with_kernel(kernel):
        params = {**variables["params"], "fusion": {**variables["params"]["fusion"],
                                                    "dense0": {**variables["params"]["fusion"]["dense0"],
                                                               "kernel": kernel}}}
        return {**variables, "params": params}

    kernel = variables["params"]["fusion"]["dense0"]["kernel"]
    zeroed = logits(cfg, with_kernel(kernel.at[3 * d:].set(0.0)))
    np.testing.assert_allclose(zeroed, logits(small("memonav"), with_kernel(kernel[:3 * d])), rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(logits(cfg, variables) - zeroed).max()) > 1e-4


def test_goal_match_is_refused_for_cnnlstm_and_needs_goal_loc():
    with pytest.raises(ValueError, match="goal_match"):
        small("cnnlstm", goal_match=True)
    cfg = small("memonav", goal_match=True)
    state = policy.initial_agent_state(cfg, B)
    loc = jnp.asarray(random_units(1, (B, cfg.embed_dim)))
    with pytest.raises(ValueError, match="goal_loc"):
        policy.agent_step(variables_of(cfg), state, random_obs(0), loc, jnp.ones(B, bool), jnp.zeros(B, bool), cfg,
                          jax.random.PRNGKey(0))


def test_goal_match_reads_only_the_cosines_to_the_goal():
    cfg = small("memonav", goal_match=True)
    variables, state = variables_of(cfg), filled_state(cfg, 3)
    obs = random_obs(5)
    loc = jnp.asarray(random_units(6, (B, cfg.embed_dim)))
    goal_loc = jnp.asarray(random_units(7, (B, cfg.embed_dim)))
    net = policy.MemoNavNet(cfg)
    run = jax.jit(lambda g, l: net.apply(variables, obs.replace(goal_loc=g), state, jnp.zeros(B, bool),
                                         forgetting=True, loc_embedding=l, rngs={"ltm": jax.random.PRNGKey(0)})[0])
    base = run(goal_loc, loc)
    np.testing.assert_allclose(run(3.0 * goal_loc, 0.5 * loc).logits, base.logits, rtol=1e-5, atol=1e-6)
    other_goal = jnp.asarray(random_units(8, (B, cfg.embed_dim)))
    assert float(jnp.abs(run(other_goal, loc).logits - base.logits).max()) > 1e-4
    assert float(jnp.abs(run(goal_loc, -loc).logits - base.logits).max()) > 1e-4  # s_cur reaches the policy


@pytest.mark.parametrize("name", ["memonav", "vgm", "cnnlstm"])
def test_the_paper_configs_leave_goal_match_off(name):
    from memonav_jax.config import load_config

    assert load_config(f"configs/{name}.yaml").agent.goal_match is False
    if name != "cnnlstm":
        assert load_config(f"configs/{name}.yaml", ["agent.goal_match=true"]).agent.goal_match is True


# ---- bearing head (beyond the paper, training only) ---------------------------------------------


@pytest.mark.slow
def test_bearing_head_adds_only_its_own_parameters_and_leaves_the_policy_unchanged():
    paper, bearing = small("memonav"), small("memonav", bearing_head=True)
    plain, headed = variables_of(paper), variables_of(bearing)
    assert set(headed["params"]) - set(plain["params"]) == {"bearing_mlp"}
    state, obs = filled_state(paper, 3), random_obs(5)
    apply = jax.jit(lambda cfg, v, o, s: policy.MemoNavNet(cfg).apply(v, o, s, jnp.zeros(B, bool), forgetting=True,
                                                                      rngs={"ltm": jax.random.PRNGKey(0)})[0],
                    static_argnums=0)  # op by op, each of the network's hundreds of ops compiles anew
    run = lambda cfg, v: apply(cfg, v, obs, state)
    shared = {**headed, "params": {k: v for k, v in headed["params"].items() if k != "bearing_mlp"}}
    with_head, without = run(bearing, headed), run(paper, shared)
    np.testing.assert_allclose(with_head.logits, without.logits, rtol=1e-6, atol=1e-7)
    assert with_head.bearing.shape == (B, 2) and float(jnp.abs(with_head.bearing).max()) > 0
    np.testing.assert_array_equal(without.bearing, np.zeros((B, 2), np.float32))


def test_bearing_coef_needs_the_head_and_is_not_negative():
    from memonav_jax import configlib
    from memonav_jax.config import load_config

    with pytest.raises(configlib.ConfigError, match="agent.bearing_head"):
        load_config("configs/quick.yaml", ["bc.bearing_coef=1.0"])
    with pytest.raises(configlib.ConfigError, match="dagger.bearing_coef"):
        load_config("configs/quick.yaml", ["dagger.bearing_coef=-1.0"])
    cfg = load_config("configs/quick.yaml", ["agent.bearing_head=true", "bc.bearing_coef=1.0"])
    assert cfg.agent.bearing_head and cfg.bc.bearing_coef == 1.0


def test_direction_input_adds_the_head_and_two_fusion_rows_and_is_refused_for_cnnlstm():
    shapes = lambda cfg: jax.tree_util.tree_map(
        lambda x: x.shape, jax.eval_shape(lambda k: policy.init_params(cfg, k, OBS), jax.random.PRNGKey(0)))
    d = SMALL["embed_dim"]
    paper, directed = shapes(small("memonav")), shapes(small("memonav", direction_input=True, direction_width=8))
    head = directed["params"].pop("direction_head")
    assert jax.tree_util.tree_leaves(head, is_leaf=lambda x: isinstance(x, tuple)) == [
        (8,), (2 * d, 8), (8,), (8, 8), (2,), (8, 2)]
    assert directed["params"]["fusion"]["dense0"]["kernel"] == (3 * d + 2, 2 * d)
    directed["params"]["fusion"]["dense0"]["kernel"] = (3 * d, 2 * d)
    assert directed == paper
    with pytest.raises(ValueError, match="direction_input"):
        small("cnnlstm", direction_input=True)


def test_direction_near_adds_the_near_logit_as_a_third_fusion_row_read_from_the_frozen_head():
    d = SMALL["embed_dim"]
    cfg = small("memonav", direction_input=True, direction_near=True, direction_width=8)
    shapes = jax.tree_util.tree_map(lambda x: x.shape, jax.eval_shape(
        lambda k: policy.init_params(cfg, k, OBS), jax.random.PRNGKey(0)))
    assert shapes["params"]["direction_head"]["Dense_2"]["kernel"] == (8, 3)
    assert shapes["params"]["fusion"]["dense0"]["kernel"] == (3 * d + 3, 2 * d)
    variables = variables_of(cfg)
    e_cur, e_goal = (jnp.asarray(random_units(k, (B, d))) for k in (7, 8))
    estimate = policy.MemoNavNet(cfg).apply(variables, e_cur, e_goal, method=policy.MemoNavNet.direction_estimate)
    direct = DirectionHead(8, 3).apply({"params": variables["params"]["direction_head"]},
                                       jnp.concatenate([e_cur, e_goal], -1))
    np.testing.assert_allclose(estimate, direct, rtol=1e-6)
    with pytest.raises(ValueError, match="direction_input=true too"):
        small("memonav", direction_near=True)


def test_direction_input_feeds_the_frozen_heads_cos_sin_through_its_fusion_rows():
    """The head's output is the two added fusion columns: with their rows zeroed the logits are the
    paper model's on the same weights; with them, the logits move with the head's output; and no
    gradient reaches the head."""
    cfg, d = small("memonav", direction_input=True, direction_width=8), SMALL["embed_dim"]
    variables, state, obs = variables_of(cfg), filled_state(cfg, 3), random_obs(5)
    net = policy.MemoNavNet(cfg)

    def logits(config, variables):
        return policy.MemoNavNet(config).apply(variables, obs, state, jnp.zeros(B, bool), forgetting=True,
                                               rngs={"ltm": jax.random.PRNGKey(0)})[0].logits

    def replaced(module, name, value):
        params = {**variables["params"], module: {**variables["params"][module], name: value}}
        return {**variables, "params": params}

    fusion0 = variables["params"]["fusion"]["dense0"]
    paper = {k: v for k, v in variables["params"].items() if k != "direction_head"}
    paper["fusion"] = {**paper["fusion"], "dense0": {**fusion0, "kernel": fusion0["kernel"][:3 * d]}}
    zeroed = replaced("fusion", "dense0", {**fusion0, "kernel": fusion0["kernel"].at[3 * d:].set(0.0)})
    np.testing.assert_allclose(logits(cfg, zeroed), logits(small("memonav"), {**variables, "params": paper}),
                               rtol=1e-5, atol=1e-6)
    head = variables["params"]["direction_head"]
    shifted = replaced("direction_head", "Dense_2", {**head["Dense_2"], "bias": head["Dense_2"]["bias"] + 1.0})
    assert float(jnp.abs(logits(cfg, shifted) - logits(cfg, variables)).max()) > 1e-4

    e_cur, e_goal = (jnp.asarray(random_units(k, (B, d))) for k in (7, 8))
    estimate = net.apply(variables, e_cur, e_goal, method=policy.MemoNavNet.direction_estimate)
    direct = DirectionHead(8).apply({"params": head}, jnp.concatenate([e_cur, e_goal], -1))
    np.testing.assert_allclose(estimate, direct, rtol=1e-6)
    grads = jax.grad(lambda p: logits(cfg, {**variables, "params": p}).sum())(variables["params"])
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree_util.tree_leaves(grads["direction_head"]))
    assert float(jnp.abs(grads["fusion"]["dense0"]["kernel"][3 * d:]).max()) > 0.0
