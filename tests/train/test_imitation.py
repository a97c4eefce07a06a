"""Imitation data and DAgger: random-phase clips, expert labels on learner states, β = 1 ≡ BC,
goal-yaw augmentation, the imitation pool kind, the expert's STOP radius, PPO's take-over options.

The tests are bound by XLA compiling their programs on the CPU, so each program is compiled once:
the setup fixture jits the programs the tests share, with the arrays that vary between tests as
arguments (one learner rollout serves β = 0 and β = 1; one expert clip every clip; one BC loss and
gradient with F_vis frozen the gradient test, β = 1's BC side and the by-hand BC loss), and the BC
and PPO updates are the stage functions of a TINY job, the programs every TINY job compiles (the
persistent compilation cache shares them with the job tests).
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from memonav_jax import world
from memonav_jax.config import load_config
from memonav_jax.configlib import ConfigError
from memonav_jax.acting import imitation
from memonav_jax.agent import policy
from memonav_jax.env import episodes, geodesic
from memonav_jax.env.geodesic import STOP
from memonav_jax.env.scenes.scene import scene_at
from memonav_jax.train import bc, dagger, losses, ppo
from memonav_jax.train import job as job_lib
from memonav_jax.train.state import new_train_state
from tests.helpers import assert_trees_equal, tiny_config


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A job of TINY's config (its actor, BC's and PPO's first pools, its compiled stage functions,
    the same programs other tests' TINY jobs compile), fresh policy and F_loc variables, and
    the programs the tests share (each compiled once for the module)."""
    cfg = tiny_config()
    job = job_lib.Job(cfg, tmp_path_factory.mktemp("pools"), tensorboard=False, quiet=True)
    try:
        actor, params, ppo_params = job.actor, job.first_pool("bc"), job.first_pool("ppo")
        functions = SimpleNamespace(bc=job.functions("bc"), ppo=job.functions("ppo"))
    finally:
        job.logger.close()
    variables = job_lib.fresh_policy(cfg, jax.random.PRNGKey(0))
    loc = job_lib.fresh_loc(actor, cfg, jax.random.PRNGKey(1))
    T, B = cfg.bc.clip_len, cfg.bc.num_envs  # every segment and clip here: BC's
    # vis_lr_scale = 0 only stops F_vis's gradient (`Actor.replay`): the loss and its parts are BC's own
    frozen = dataclasses.replace(cfg.bc, vis_lr_scale=0.0)
    bc_grad = jax.grad(bc.bc_loss, has_aux=True)
    programs = SimpleNamespace(
        carry=jax.jit(lambda k: actor.initial_carry(params, k, B)),
        learner=jax.jit(lambda c, k, beta: imitation.learner_segment(actor, variables, loc, params, c, k, T, beta,
                                                                     "expert")),
        clip=jax.jit(lambda s: imitation.expert_clip(actor, loc, params, s, T)),
        augment=jax.jit(imitation.augment_goal_yaw),
        # (grads, parts) of BC's loss with F_vis frozen, for any state, pool, clip and key
        frozen_bc=jax.jit(lambda p, st, env_params, start, records, key: bc_grad(p, st, actor, frozen, env_params,
                                                                                 start, records, key)),
    )
    return SimpleNamespace(cfg=cfg, actor=actor, params=params, ppo_params=ppo_params, variables=variables, loc=loc,
                           T=T, B=B, functions=functions, programs=programs)


@pytest.fixture(scope="module")
def episodes_at_start(setup):
    """BC's envs started with key 2: their carry and the expert's clip from there."""
    carry = setup.programs.carry(jax.random.PRNGKey(2))
    _, clip, _ = setup.programs.clip(carry.env_state)
    return carry, clip


@pytest.fixture(scope="module")
def frozen_bc_on_clip(setup, episodes_at_start):
    """A fresh BC state and (grads, parts) of its loss, F_vis frozen, on the clip from key 2."""
    _, clip = episodes_at_start
    state = new_train_state(setup.variables, setup.loc, bc.bc_optimizer(setup.cfg.bc), jax.random.PRNGKey(4))
    start = policy.initial_agent_state(setup.cfg.agent, setup.B)
    return state, setup.programs.frozen_bc(state.params, state, setup.params, start, clip, jax.random.PRNGKey(5))


def learner(setup, carry, beta, key=3):
    """The learner's segment from `carry` with β = beta (wrong STOPs replaced by the expert's)."""
    return setup.programs.learner(carry, jax.random.PRNGKey(key), jnp.float32(beta))


@pytest.mark.slow
def test_labels_are_the_experts_action_at_each_visited_state(setup, episodes_at_start):
    params = setup.params
    _, segment, _, _ = learner(setup, episodes_at_start[0], 0.0)
    rec = segment.records
    expert_cfg = geodesic.expert_for(setup.cfg.env.success_distance)
    field = lambda e, g: params.pool.fields[e, g].astype(jnp.float32)
    at_state = jax.jit(jax.vmap(jax.vmap(lambda e, g, p: geodesic.expert_action(field(e, g), p, expert_cfg))))
    np.testing.assert_array_equal(segment.expert_action, at_state(rec.episode, rec.goal_index, rec.pose))
    # β = 0: the learner's own actions are executed, except its wrong STOPs, replaced by the expert's
    wrong = np.asarray(segment.wrong_stop)
    np.testing.assert_array_equal(np.asarray(rec.action)[~wrong], np.asarray(segment.learner_action)[~wrong])
    np.testing.assert_array_equal(np.asarray(rec.action)[wrong], np.asarray(segment.expert_action)[wrong])
    assert not np.any((np.asarray(rec.action) == STOP) & (np.asarray(segment.expert_action) != STOP))


def test_wrong_stop_end_lets_the_learners_stop_end_the_episode():
    learner_action = jnp.array([STOP, STOP, 1, STOP])
    expert_action = jnp.array([1, STOP, 2, 3])
    use_expert = jnp.array([False, False, False, True])
    executed, wrong = imitation.mixed_action(learner_action, expert_action, use_expert, "end")
    np.testing.assert_array_equal(executed, [STOP, STOP, 1, 3])
    np.testing.assert_array_equal(wrong, [True, False, False, False])
    executed, _ = imitation.mixed_action(learner_action, expert_action, use_expert, "expert")
    np.testing.assert_array_equal(executed, [1, STOP, 1, 3])


@pytest.mark.slow
def test_beta_one_reproduces_bc_on_the_same_episodes(setup, episodes_at_start, frozen_bc_on_clip):
    cfg, actor, params = setup.cfg, setup.actor, setup.params
    carry, clip = episodes_at_start
    _, segment, _, _ = learner(setup, carry, 1.0)
    for name in ("episode", "goal_index", "pose", "action", "episode_start", "done"):
        np.testing.assert_array_equal(getattr(segment.records, name), getattr(clip, name))
    state, (_, bc_parts) = frozen_bc_on_clip  # BC's loss on the clip: key 5, the agent's initial state
    start = policy.initial_agent_state(cfg.agent, setup.B)
    returns = jnp.zeros_like(clip.reward)
    dagger_ce = jax.jit(lambda st, sg, r, k: dagger.dagger_loss(st.params, st, actor, cfg.dagger, params, start, sg,
                                                                r, k)[1]["action_ce"])
    np.testing.assert_allclose(dagger_ce(state, segment, returns, jax.random.PRNGKey(5)), bc_parts["action_ce"],
                               rtol=1e-5)
    dropping = dataclasses.replace(cfg.dagger, prev_action_dropout=0.5)
    dropped_ce = jax.jit(lambda st, sg, r, k: dagger.dagger_loss(st.params, st, actor, dropping, params, start, sg,
                                                                 r, k)[1]["action_ce"])
    assert abs(float(dropped_ce(state, segment, returns, jax.random.PRNGKey(5))) - float(bc_parts["action_ce"])) > 1e-6


@pytest.mark.slow
def test_a_frozen_f_vis_gets_no_gradient_and_the_rest_does(frozen_bc_on_clip):
    _, (grads, _) = frozen_bc_on_clip
    grads, norm = dict(grads), jax.jit(optax.tree_utils.tree_norm)
    assert float(norm(grads.pop("visual_encoder"))) == 0.0
    assert float(norm(grads)) > 0.0


@pytest.mark.slow
def test_previous_action_dropout_reaches_bc_and_the_change_accuracy_is_logged(setup, episodes_at_start,
                                                                             frozen_bc_on_clip):
    _, clip = episodes_at_start
    state, (_, kept) = frozen_bc_on_clip
    dropping = dataclasses.replace(setup.cfg.bc, vis_lr_scale=0.0, prev_action_dropout=0.5)
    start = policy.initial_agent_state(setup.cfg.agent, setup.B)
    parts = jax.jit(lambda st: bc.bc_loss(st.params, st, setup.actor, dropping, setup.params, start, clip,
                                          jax.random.PRNGKey(5))[1])(state)
    assert abs(float(parts["action_ce"]) - float(kept["action_ce"])) > 1e-6
    assert 0.0 < float(kept["change_share"]) < 1.0 and 0.0 <= float(kept["acc/change"]) <= 1.0


def test_the_bearing_loss_is_logged_at_coef_zero_and_adds_only_with_its_coef(monkeypatch):
    offset = jnp.array([[0.0, np.pi / 2], [np.pi, -np.pi / 2]])  # (T, B) the path's direction, radians
    monkeypatch.setattr(bc.imitation, "segment_bearing", lambda actor, env_params, records: offset)
    predicted = jnp.array([[[1.0, 0.0], [0.0, 0.0]], [[0.0, 1.0], [0.5, -0.5]]])  # (T, B, 2) cos, sin
    by_hand = np.mean([0.0, 1.0, 1.0 + 1.0, 0.25 + 0.25])  # squared error to (cos, sin) of each offset
    with_head, without = (SimpleNamespace(cfg=SimpleNamespace(bearing_head=h)) for h in (True, False))
    out = SimpleNamespace(bearing=predicted)
    for coef, added in ((0.0, 0.0), (2.0, 2.0 * by_hand)):
        parts = {}
        term = bc.bearing_term(parts, with_head, None, None, out, coef)
        np.testing.assert_allclose(float(parts["bearing"]), by_hand, rtol=1e-6)
        np.testing.assert_allclose(float(term), added, rtol=1e-6)
    parts = {}
    assert bc.bearing_term(parts, without, None, None, out, 2.0) == 0.0 and parts == {}


@pytest.mark.parametrize("section", ["bc", "dagger"])
@pytest.mark.parametrize("rate", ["-0.1", "1.0"])
def test_a_previous_action_dropout_outside_0_1_is_refused_with_its_key(section, rate):
    with pytest.raises(ConfigError, match=rf"{section}\.prev_action_dropout must be a probability in \[0, 1\)"):
        load_config(None, [f"{section}.prev_action_dropout={rate}"])
    assert getattr(load_config(None, [f"{section}.prev_action_dropout=0.25"]), section).prev_action_dropout == 0.25


def test_beta_schedule_runs_from_start_to_end():
    cfg = tiny_config("dagger.beta_start=0.8", "dagger.beta_end=0.2", "dagger.beta_updates=4").dagger
    np.testing.assert_allclose([dagger.beta_at(cfg, u) for u in (0, 2, 4, 10)], [0.8, 0.5, 0.2, 0.2], rtol=1e-6)


@pytest.fixture(scope="module")
def bc_streams(setup):
    """The job's BC streams of its first pool (random phases up to one clip) and the clip they walk next."""
    streams = setup.functions.bc.new_carry(setup.params, 0)
    _, records, _ = setup.programs.clip(streams)
    return streams, records


@pytest.mark.slow
def test_clips_start_at_random_phases_with_memory_reset(setup, bc_streams):
    streams, records = bc_streams
    assert setup.cfg.bc.random_phase
    assert len(set(np.asarray(streams.episode.step).tolist())) > 2  # streams at different phases
    assert np.all(records.episode_start[0])
    assert np.any(records.step[0] > 0)  # some clips start inside their episode


@pytest.mark.slow
def test_goal_yaw_augmentation_rolls_each_goal_panorama(setup):
    params = setup.params
    rolled = setup.programs.augment(params, jax.random.PRNGKey(7))
    width = params.goal_rgb.shape[3]
    shifts = set()
    for p in range(params.goal_rgb.shape[0]):
        original, seen = np.asarray(params.goal_rgb[p, 0]), np.asarray(rolled.goal_rgb[p, 0])
        matches = [s for s in range(width) if np.array_equal(np.roll(original, s, axis=1), seen)]
        assert matches, f"goal panorama {p} is not a column roll of the original"
        shifts.add(matches[0])
        np.testing.assert_array_equal(np.roll(np.asarray(params.goal_depth[p, 0]), matches[0], axis=1),
                                      np.asarray(rolled.goal_depth[p, 0]))
    assert len(shifts) > 1


@pytest.mark.slow
def test_bc_trains_on_the_rolled_goal_panoramas(setup, bc_streams):
    cfg, actor, params, fns = setup.cfg, setup.actor, setup.params, setup.functions.bc
    streams, records = bc_streams
    assert cfg.bc.goal_yaw_augment
    state = new_train_state(setup.variables, setup.loc, fns.optimizer, fns.state_key)
    on = fns.update(params, state, streams)[2]["bc/action_ce"]  # the job's BC update
    # by hand: the clip replayed on the goal panoramas rolled with the update's augmentation key
    _, k_aug, k_loss = jax.random.split(state.key, 3)
    start = policy.initial_agent_state(cfg.agent, setup.B)
    st = state.replace(batch_stats=actor.updated_input_stats(state.batch_stats, actor.observation(streams)))
    ce = lambda p: setup.programs.frozen_bc(st.params, st, p, start, records, k_loss)[1]["action_ce"]
    by_hand, unrolled = ce(setup.programs.augment(params, k_aug)), ce(params)
    np.testing.assert_allclose(on, by_hand, rtol=1e-5)
    assert abs(float(on) - float(unrolled)) > 1e-7  # the policy is not rotation invariant: the roll matters


def test_stop_labels_are_weighted():
    labels = jnp.array([[STOP, 1], [2, STOP]])
    np.testing.assert_array_equal(imitation.class_weights(labels, 4.0), [[4.0, 1.0], [1.0, 4.0]])


def test_imitation_pool_mixes_one_goal_and_multi_goal_episodes():
    scene = scene_at(world.scene_bank(tiny_config(), "train"), 0)
    eps = episodes.sample_episodes(scene, "imitation", 40, np.random.default_rng(0))
    counts = {e.num_goals for e in eps}
    assert 1 in counts and counts & {2, 3, 4}
    assert all(1.5 - 0.01 <= e.geodesic[0] <= 10.0 + 0.01 for e in eps if e.num_goals == 1)
    assert episodes.num_goals_of("imitation") == 4


def test_the_expert_stops_inside_the_success_radius_with_its_margin():
    expert_cfg = geodesic.expert_for(1.0)
    assert expert_cfg.stop_radius == pytest.approx(1.0 - geodesic.STOP_MARGIN)
    free = np.ones((40, 40), bool)
    field = geodesic.distance_fields_reference(free, np.array([[20, 20]]))[0]
    action = jax.jit(lambda pose: geodesic.expert_action(field, pose, expert_cfg))  # one compile for both poses
    at = lambda d: int(action(jnp.array([2.05 + d, 2.05, 0.0])))
    assert at(0.7) == STOP and at(0.9) != STOP
    with pytest.raises(ValueError, match="margin"):
        geodesic.expert_for(0.1)


@pytest.mark.slow
def test_ppo_value_warmup_changes_only_the_critic(setup):
    pcfg, fns, params = setup.cfg.ppo, setup.functions.ppo, setup.ppo_params
    assert pcfg.value_warmup_updates >= 1 and pcfg.expert_coef > 0  # TINY's PPO: a critic warm-up, an expert term
    state = new_train_state(setup.variables, setup.loc, fns.optimizer, fns.state_key)
    new_state, _, metrics = fns.update(params, state, fns.new_carry(params, 0))  # the job's first PPO update
    assert float(metrics["train/value_warmup"]) == 1.0
    assert float(metrics["train/expert_weight"]) == pytest.approx(pcfg.expert_coef)
    assert "train/expert_ce" in metrics
    for name in state.params:
        same = all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(state.params[name]),
                                                        jax.tree_util.tree_leaves(new_state.params[name])))
        assert same == (name != "critic"), name


def test_value_clip_zero_is_the_plain_squared_error_and_expert_weight_decays():
    value, old, returns = jnp.array([[3.0]]), jnp.array([[0.0]]), jnp.array([[5.0]])
    zeros = jnp.zeros((1, 1))
    logits, action = jnp.zeros((1, 1, 4)), jnp.zeros((1, 1), jnp.int32)
    plain = losses.ppo_losses(logits, value, action, zeros, old, zeros, returns, 0.2, 0.0)["value"]
    clipped = losses.ppo_losses(logits, value, action, zeros, old, zeros, returns, 0.2, 1.0)["value"]
    assert float(plain) == pytest.approx(0.5 * 4.0) and float(clipped) == pytest.approx(0.5 * 16.0)
    np.testing.assert_allclose([losses.decayed(0.5, 4, u) for u in (0, 2, 4, 8)], [0.5, 0.25, 0.0, 0.0])
    assert float(losses.decayed(0.5, 0, 100)) == 0.5


@pytest.mark.parametrize("stop_coef", [0.0, 2.0])
def test_ppo_adds_the_stop_term_with_its_coef_and_logs_both_expert_terms(stop_coef):
    cfg = load_config(None, ["ppo.expert_coef=0.5", f"ppo.stop_coef={stop_coef}"]).ppo
    assert cfg.needs_expert_labels
    logits = jnp.array([[[2.0, 0.0, 1.0, 0.0], [0.0, 3.0, 0.0, 0.0]]])  # (T, B, A)
    labels, weight = jnp.array([[STOP, 1]]), jnp.ones((1, 2))
    parts = {}
    term = ppo.expert_terms(parts, cfg, logits, labels, weight, 0.25)
    expected = 0.25 * losses.behaviour_cloning_loss(logits, labels, weight) + stop_coef * losses.stop_binary_cross_entropy(
        logits, labels == STOP, weight)
    np.testing.assert_allclose(float(term), float(expected), rtol=1e-6)
    assert set(parts) == {"expert_ce", "stop_bce"} and float(parts["stop_bce"]) > 0


def test_ppo_records_expert_labels_for_the_stop_term_alone_and_refuses_a_negative_one():
    assert load_config(None, ["ppo.stop_coef=1.0"]).ppo.needs_expert_labels
    assert not load_config(None, []).ppo.needs_expert_labels
    with pytest.raises(ConfigError, match=r"ppo\.stop_coef must be >= 0"):
        load_config(None, ["ppo.stop_coef=-1"])


REHEARSING = ("run.stages=[dagger]", "dagger.updates=3", "eval.every=0", "dagger.rehearsal_envs=2")


@pytest.mark.slow
def test_dagger_resume_is_exact(tmp_path):
    """With rehearsal on, so the expert streams are restored with the learner's envs."""
    cfg = tiny_config(*REHEARSING)
    full, _ = job_lib.run(cfg, tmp_path / "full", tensorboard=False)
    assert job_lib.run(cfg, tmp_path / "cut", tensorboard=False, stop_after=2) is None  # stops inside DAgger
    resumed, _ = job_lib.run(cfg, tmp_path / "cut", resume=True, tensorboard=False)
    assert_trees_equal(resumed, full)


@pytest.mark.slow
def test_rehearsal_adds_bcs_loss_on_the_next_clip_of_the_expert_streams(setup, tmp_path):
    cfg = tiny_config(*REHEARSING)
    job = job_lib.Job(cfg, tmp_path, tensorboard=False, quiet=True)
    try:
        fns, params = job.functions("dagger"), job.first_pool("dagger")
        actor = job.actor_for(cfg.dagger.noise)
    finally:
        job.logger.close()
    carry = fns.new_carry(params, 0)
    assert carry.rollout.env_state.done.shape == (cfg.dagger.num_envs,)
    assert carry.streams.done.shape == (cfg.dagger.rehearsal_envs,)
    state = new_train_state(setup.variables, setup.loc, fns.optimizer, fns.state_key)
    _, moved, metrics = fns.update(params, state, carry)

    @jax.jit
    def by_hand(state, carry):
        """The streams' next clip and BC's loss on it, with the update's input stats and key."""
        streams, clip, _ = imitation.expert_clip(actor, setup.loc, params, carry.streams, cfg.dagger.rollout_len)
        start = policy.initial_agent_state(cfg.agent, cfg.dagger.rehearsal_envs)
        seen = state.replace(batch_stats=actor.updated_input_stats(state.batch_stats,
                                                                   actor.observation(carry.rollout.env_state)))
        k_loss = jax.random.split(state.key, 3)[2]
        _, parts = bc.bc_loss(state.params, seen, actor, cfg.dagger, params, start, clip,
                              jax.random.fold_in(k_loss, dagger.REHEARSAL_KEY_ID))
        return streams, parts

    streams, parts = by_hand(state, carry)
    assert_trees_equal(moved.streams, streams)  # the streams go on where their clip ended
    np.testing.assert_allclose(metrics["dagger/rehearsal/action_ce"], parts["action_ce"], rtol=1e-4)
    np.testing.assert_allclose(metrics["dagger/rehearsal/accuracy"], parts["accuracy"])
    assert "dagger/action_ce" in metrics and "dagger/success" in metrics  # the on-policy part is still there


def test_rehearsal_counts_its_env_steps_and_refuses_negative_sizes():
    from memonav_jax.config import env_steps_per_update

    cfg = tiny_config("dagger.rehearsal_envs=4")
    assert env_steps_per_update(cfg, "dagger") == (cfg.dagger.num_envs + 4) * cfg.dagger.rollout_len
    for key in ("rehearsal_envs", "rehearsal_coef"):
        with pytest.raises(ConfigError, match=f"dagger.{key}"):
            tiny_config(f"dagger.{key}=-1")
