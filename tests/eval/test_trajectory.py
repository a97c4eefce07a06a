"""The episode recorder: shapes, memory invariants (forgotten ⊆ valid, edges on valid nodes,
attention 0 on forgotten nodes), node positions vs a step-by-step reference, the done latch
against the latched measures, determinism, re-rendered views, argument checks and the host
helpers (episode length, path, goal switches, LTM change, STOP trace) on a hand-made record, and
the STOP signals (P(STOP), the geodesic distance, the distance head's estimate)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax import world
from memonav_jax.evaluate import trajectory
from memonav_jax.acting.actor import Actor
from memonav_jax.config import load_config
from memonav_jax.train import job

MAX_STEPS = 24
FORGET = 0.5
IDS = np.array([0, 2, 1])
TINY = ["env.max_steps=24", "agent.similarity_threshold=0.99", f"agent.forget_fraction={FORGET}",
        "agent.vis_blocks=[1, 1, 1, 1]", "agent.graph_layers=1"]


def with_stop_bias(variables, bias: float):
    """The variables with the STOP logit's bias set to `bias` (very negative: never stops)."""
    params = jax.tree_util.tree_map(lambda x: x, variables["params"])
    params["actor"]["bias"] = jnp.array([bias, 0.0, 0.0, 0.0], jnp.float32)
    return {**variables, "params": params}


@pytest.fixture(scope="module")
def setup():
    cfg = load_config("configs/quick.yaml", TINY)
    env = world.make_env(cfg)
    actor = Actor(env, cfg.agent)
    params = world.episode_params(env, world.scene_bank(cfg, "val"), "1goal_easy", 3, seed=0)
    # jitted init with an rbg key compiles in a third of the time of eager / threefry init
    variables = jax.jit(job.fresh_policy, static_argnums=0)(cfg, jax.random.key(0, impl="rbg"))
    loc_variables = jax.jit(lambda k: job.fresh_loc(actor, cfg, k))(jax.random.key(1, impl="rbg"))
    record = lambda v: trajectory.record_episodes(actor, v, loc_variables, params, IDS, jax.random.PRNGKey(2))
    walking = record(with_stop_bias(variables, -30.0))
    return dict(cfg=cfg, env=env, actor=actor, params=params, variables=variables, loc=loc_variables,
                record=record, walking=walking)


@pytest.fixture(scope="module")
def stopping(setup):
    return setup["record"](with_stop_bias(setup["variables"], 30.0))


@pytest.mark.slow
def test_shapes(setup):
    traj, cfg = setup["walking"], setup["cfg"]
    t, e, m, d = MAX_STEPS, len(IDS), cfg.agent.capacity, cfg.agent.embed_dim
    assert traj.num_steps == t and traj.num_envs == e
    expected = dict(pose=(t, e, 3), goal_index=(t, e), action=(t, e), done=(t, e), valid=(t, e, m),
                    adjacency=(t, e, m, m), current=(t, e), forgotten=(t, e, m), goal_attention=(t, e, m),
                    ltm=(t, e, d), node_xy=(t, e, m, 2), goal_distance=(t, e), stop_prob=(t, e), closeness=(t, e),
                    final_pose=(e, 3), goals=(e, 1, 3))
    for name, shape in expected.items():
        assert getattr(traj, name).shape == shape, name
    np.testing.assert_array_equal(traj.episode_ids, IDS)
    np.testing.assert_allclose(traj.start, np.asarray(setup["params"].pool.start)[IDS])


@pytest.mark.slow
def test_stop_signals(setup, stopping):
    """P(STOP) follows the STOP bias; the distance is the env's geodesic one and starts at the
    episode's; the head's estimate is a probability."""
    walking = setup["walking"]
    assert np.all(walking.stop_prob < 1e-9) and np.all(stopping.stop_prob[0] > 0.999)
    first_goal = np.asarray(setup["params"].pool.goals)[IDS, 0, :2]
    start = np.asarray(setup["params"].pool.start)[IDS, :2]
    assert np.all(walking.goal_distance[0] >= np.linalg.norm(first_goal - start, axis=-1) - 1e-3), \
        "the geodesic is never shorter than the straight line"
    assert np.all((walking.closeness > 0) & (walking.closeness < 1))
    trace = walking.stop_trace(0)
    np.testing.assert_allclose(trace["closeness_label"], np.maximum(1 - walking.goal_distance[:, 0] / 2, 0))


@pytest.mark.slow
def test_memory_invariants(setup):
    traj = setup["walking"]
    assert not np.any(traj.forgotten & ~traj.valid), "forgotten must be a subset of valid"
    adj = traj.adjacency
    np.testing.assert_array_equal(adj, np.swapaxes(adj, -1, -2))
    assert not np.any(adj & ~(traj.valid[..., :, None] & traj.valid[..., None, :]))
    assert np.all(np.take_along_axis(traj.valid, traj.current[..., None], axis=-1)), "current node must be valid"
    assert traj.valid.sum(-1).max() > 3, "the walking agent should build a map of several nodes"


@pytest.mark.slow
def test_forgetting_recorded_after_the_update(setup):
    traj = setup["walking"]
    nodes, forgotten = traj.valid.sum(-1), traj.forgotten.sum(-1)
    assert np.all(forgotten >= np.floor(FORGET * nodes + 1e-4)), "the ⌊p·N⌋ lowest-attention nodes are forgotten"
    assert forgotten.max() > 0


@pytest.mark.slow
def test_attention_is_zero_on_masked_slots(setup):
    traj = setup["walking"]
    att = traj.goal_attention
    assert np.all(att >= 0) and np.all(att.sum(-1) <= 1 + 1e-5)
    assert np.all(att[~traj.valid] == 0)
    slots = np.arange(att.shape[-1])
    still_forgotten = traj.forgotten[:-1] & traj.forgotten[1:] & (slots != traj.current[1:, :, None])
    assert still_forgotten.any()
    assert np.all(att[1:][still_forgotten] == 0), "a node forgotten at t-1 must get no attention at t"


def reference_node_xy(traj) -> np.ndarray:
    """Node positions replayed step by step: a node moves to the agent when it becomes current."""
    out = np.full(traj.node_xy.shape, np.nan, np.float32)
    for e in range(traj.num_envs):
        xy = np.full(traj.node_xy.shape[2:], np.nan, np.float32)
        for t in range(traj.num_steps):
            if t == 0 or traj.current[t, e] != traj.current[t - 1, e]:
                xy[traj.current[t, e]] = traj.pose[t, e, :2]
            xy[~traj.valid[t, e]] = np.nan
            out[t, e] = xy
    return out


@pytest.mark.slow
def test_node_positions_match_reference(setup):
    traj = setup["walking"]
    np.testing.assert_allclose(traj.node_xy, reference_node_xy(traj), rtol=0, atol=1e-6)
    assert np.all(np.isfinite(traj.node_xy[traj.valid])) and np.all(np.isnan(traj.node_xy[~traj.valid]))
    moved = np.linalg.norm(traj.pose[-1, :, :2] - traj.pose[0, :, :2], axis=-1)
    assert moved.max() > 0.2, "the walking agent should leave its start"


@pytest.mark.slow
def test_done_latch_and_lengths(setup, stopping):
    walking = setup["walking"]
    for traj in (walking, stopping):
        assert np.all(np.diff(traj.done.astype(int), axis=0) >= 0), "done must latch"
        lengths = [traj.episode_length(i) for i in range(traj.num_envs)]
        np.testing.assert_array_equal(lengths, traj.measures["episode/steps"])
        np.testing.assert_allclose([np.linalg.norm(np.diff(traj.path(i), axis=0), axis=-1).sum()
                                    for i in range(traj.num_envs)], traj.measures["episode/path_length"], atol=1e-4)
    assert [walking.episode_length(i) for i in range(3)] == [MAX_STEPS] * 3
    assert [stopping.episode_length(i) for i in range(3)] == [1] * 3
    assert np.all(stopping.action[0] == 0) and np.all(stopping.done)
    np.testing.assert_allclose(stopping.final_pose, stopping.pose[0], atol=1e-4)


@pytest.mark.slow
def test_same_key_same_record(setup):
    again = setup["record"](with_stop_bias(setup["variables"], -30.0))
    for field in ("pose", "action", "valid", "forgotten", "node_xy", "ltm"):
        np.testing.assert_array_equal(getattr(again, field), getattr(setup["walking"], field), err_msg=field)


@pytest.mark.slow
def test_views_are_the_env_observations(setup):
    traj, env, params = setup["walking"], setup["env"], setup["params"]
    rgb, goal_rgb = trajectory.views_at(env, params, traj, 1, [0, 5, 7])  # padded to 4 inside, sliced back
    assert rgb.shape == goal_rgb.shape == (3, *np.asarray(params.goal_rgb).shape[2:])
    first = jax.jit(env.reset_to)(params, jnp.int32(IDS[1]), jax.random.PRNGKey(0)).obs
    np.testing.assert_array_equal(rgb[0], np.asarray(first["rgb"]))
    np.testing.assert_array_equal(goal_rgb[1], np.asarray(params.goal_rgb[IDS[1], 0]))
    assert not np.array_equal(rgb[0], rgb[1]), "the agent moved and turned between step 0 and 5"
    with pytest.raises(ValueError, match="episode length"):
        trajectory.views_at(env, params, traj, 1, [MAX_STEPS])


@pytest.mark.slow
@pytest.mark.parametrize("ids, message", [
    (np.array([0, 3]), "outside the pool of 3"),
    (np.array([[0]]), "1-D"),
    (np.array([0.5]), "int"),
    (np.array([], np.int32), "non-empty"),
])
def test_bad_episode_ids(setup, ids, message):
    with pytest.raises(ValueError, match=message):
        trajectory.record_episodes(setup["actor"], setup["variables"], setup["loc"], setup["params"], ids,
                                   jax.random.PRNGKey(0))


@pytest.mark.slow
def test_bad_flags(setup):
    args = (setup["actor"], setup["variables"], setup["loc"], setup["params"], IDS, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="greedy"):
        trajectory.record_episodes(*args, greedy=1)
    with pytest.raises(ValueError, match="forgetting"):
        trajectory.record_episodes(*args, forgetting="yes")


def hand_made(goal_index, done, ltm) -> trajectory.Trajectory:
    """A 1-env record of T steps with given goals (T,), done latch (T,) and LTM (T, D)."""
    t = len(goal_index)
    pose = np.stack([np.arange(t), np.zeros(t), np.zeros(t)], -1)[:, None].astype(np.float32)
    zeros = lambda *shape: np.zeros((t, 1, *shape), np.float32)
    return trajectory.Trajectory(
        pose=pose, goal_index=np.asarray(goal_index)[:, None], action=np.ones((t, 1), np.int32),
        done=np.asarray(done)[:, None], valid=zeros(2).astype(bool), adjacency=zeros(2, 2).astype(bool),
        current=np.zeros((t, 1), np.int32), forgotten=zeros(2).astype(bool), goal_attention=zeros(2),
        ltm=np.asarray(ltm, np.float32)[:, None], node_xy=zeros(2, 2), goal_distance=np.linspace(3, 0.5, t)[:, None],
        stop_prob=np.linspace(0, 1, t)[:, None], closeness=np.full((t, 1), 0.5), episode_ids=np.array([0]),
        scene_index=np.array([0]), num_goals=np.array([3]), start=pose[0], goals=np.zeros((1, 3, 3)),
        final_pose=np.array([[9.0, 1.0, 0.0]], np.float32), measures={})


def test_host_helpers_on_a_hand_made_record():
    ltm = [[0, 0], [3, 4], [3, 4], [0, 0], [1, 1], [5, 5]]
    traj = hand_made([0, 0, 1, 1, 2, 2], [False, False, False, False, True, True], ltm)
    assert traj.episode_length(0) == 5
    np.testing.assert_array_equal(traj.goal_switches(0), [2, 4])
    np.testing.assert_allclose(traj.ltm_change(0), [5.0, 0.0, 5.0, np.sqrt(2)])
    np.testing.assert_allclose(traj.path(0), [[0, 0], [1, 0], [2, 0], [3, 0], [4, 0], [9, 1]])
    trace = traj.stop_trace(0)
    assert {k: v.shape for k, v in trace.items()} == dict.fromkeys(trace, (5,))
    np.testing.assert_allclose(trace["goal_distance"], np.linspace(3, 0.5, 6)[:5])
    np.testing.assert_allclose(trace["closeness_label"], [0, 0, 0, 0.25, 0.5])
    never = dataclasses.replace(traj, done=np.zeros((6, 1), bool))
    assert never.episode_length(0) == 6
    with pytest.raises(ValueError, match="env index"):
        traj.episode_length(1)
