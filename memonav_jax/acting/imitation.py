"""Imitation data: expert clips at random phases, learner rollouts labelled by the expert, and the
goal-panorama yaw augmentation.

Expert clips (REFERENCE §BC): the expert walks continuous streams of pool episodes; every update
cuts the next `clip_len` steps out of each stream, so a clip starts wherever its episode stands
(a random phase once the streams are desynchronised by `warm_start`).  `clip_records` marks the
clip's first step as an episode start, so the replay resets the memory, the LSTM and the time
index there, as the reference does at a demo offset.

Learner rollouts (DAgger, PPO with an expert term): the policy acts, the in-env expert labels
every visited state, and with probability β the expert's action is executed instead.  A learner
STOP the expert would not make is a wrong STOP: `wrong_stop="expert"` executes the expert's
action instead (the episode goes on), `"end"` lets the STOP end the episode.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
from flax import struct

from memonav_jax.acting.actor import Actor, EpisodeStats, RolloutCarry, StepRecord, sum_stats
from memonav_jax.env import geodesic
from memonav_jax.env.geodesic import STOP
from memonav_jax.env.navenv import EnvParams, NavState

WrongStop = Literal["expert", "end"]


@struct.dataclass
class LabelledSegment:
    """A learner rollout (T, B): `records.action` is the executed action (what the memory and the
    previous-action input are built from); expert_action the expert's label at each visited state;
    learner_action what the policy chose; stop_prob its P(STOP); wrong_stop a learner STOP where the
    expert did not stop."""

    records: StepRecord
    expert_action: jnp.ndarray
    learner_action: jnp.ndarray
    stop_prob: jnp.ndarray
    wrong_stop: jnp.ndarray


def select(mask, on_true, on_false):
    """Per-env `where` over two pytrees with leading axis B; mask (B,) bool."""
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), on_true, on_false)


def warm_start(actor: Actor, env_params: EnvParams, key, num_envs: int, max_phase: int) -> NavState:
    """`num_envs` fresh envs, env b advanced by the expert a uniform 0..max_phase−1 steps (episodes
    that end auto-reset), so the streams' clips start at unrelated phases of their episodes."""
    k_reset, k_phase = jax.random.split(key)
    state = actor.reset(env_params, k_reset, num_envs)
    if max_phase <= 0:
        return state
    phase = jax.random.randint(k_phase, (num_envs,), 0, max_phase)
    expert = jax.vmap(actor.env.expert_action, in_axes=(None, 0))
    forgetting = actor.cfg.forgetting_active(train=True)  # as the replay that trains on the segment

    def body(s, t):
        moved = actor.env_step(env_params, s, expert(env_params, s), render=False)
        return select(t < phase, moved, s), None

    state, _ = jax.lax.scan(body, state.replace(obs={}), jnp.arange(max_phase))
    return actor.shard(actor.observe(env_params, state))


def clip_records(records: StepRecord) -> StepRecord:
    """The records (T, B) with their first step marked as an episode start (memory and time reset)."""
    return records.replace(episode_start=records.episode_start.at[0].set(True))


def expert_clip(actor: Actor, loc_variables, env_params: EnvParams, env_state: NavState, length: int):
    """The next `length` expert steps of every stream as a clip. Returns (state, records (T, B), stats)."""
    env_state, records, stats = actor.expert_segment(loc_variables, env_params, env_state, length)
    return env_state, clip_records(records), stats


def mixed_action(learner_action, expert_action, use_expert, wrong_stop: WrongStop):
    """(executed action, wrong STOP flag), all (B,): the expert's action where `use_expert`, else
    the learner's, with a wrong learner STOP replaced by the expert's action under "expert"."""
    wrong = (learner_action == STOP) & (expert_action != STOP) & ~use_expert
    executed = jnp.where(use_expert, expert_action, learner_action)
    if wrong_stop == "expert":
        executed = jnp.where(wrong, expert_action, executed)
    return executed.astype(jnp.int32), wrong


def learner_segment(actor: Actor, variables, loc_variables, env_params: EnvParams, carry: RolloutCarry, key,
                    length: int, beta, wrong_stop: WrongStop = "expert"):
    """`length` steps where the policy acts (sampled) and the expert labels the visited states.

    beta: () probability, per step and env, of executing the expert's action.  The recorded
    log_prob is that of the executed action under the policy.
    Returns (carry, LabelledSegment (T, B), EpisodeStats, last_value (B,)).
    """
    if wrong_stop not in ("expert", "end"):
        raise ValueError(f"wrong_stop must be 'expert' or 'end', got {wrong_stop!r}")
    table = actor.goal_table(variables, env_params, length + 1, carry.env_state.done.shape[0], loc_variables)
    expert = jax.vmap(actor.env.expert_action, in_axes=(None, 0))
    forgetting = actor.cfg.forgetting_active(train=True)  # as the replay that trains on the segment

    def body(c, k):
        k_act, k_mix = jax.random.split(k)
        action, _, value, loc, out, agent_state = actor.act(variables, loc_variables, c, k_act, goal_table=table,
                                                                 forgetting=forgetting)
        label = expert(env_params, c.env_state)
        use_expert = jax.random.uniform(k_mix, action.shape) < beta
        executed, wrong = mixed_action(action, label, use_expert, wrong_stop)
        log_prob = jnp.take_along_axis(jax.nn.log_softmax(out.logits), executed[:, None], axis=-1)[:, 0]
        next_state = actor.env_step(env_params, c.env_state, executed)
        rec = actor.record(c.env_state, loc, executed, log_prob, value, next_state)
        seg = LabelledSegment(records=rec, expert_action=label, learner_action=action,
                              stop_prob=jax.nn.softmax(out.logits)[:, STOP], wrong_stop=wrong)
        return RolloutCarry(next_state, agent_state.replace(prev_action=executed)), (seg, EpisodeStats.of(next_state))

    keys = jax.random.split(key, length + 1)
    carry, (segment, stats) = jax.lax.scan(body, carry, keys[:-1])
    _, _, last_value, _, _, _ = actor.act(variables, loc_variables, carry, keys[-1], goal_table=table,
                                          forgetting=forgetting)
    return actor.shard(carry), segment, sum_stats(stats), last_value


def segment_distance(actor: Actor, env_params: EnvParams, records: StepRecord) -> jnp.ndarray:
    """(T, B) geodesic metres from each recorded pose to its current goal."""
    one = lambda e, g, pose: actor.env.distance(env_params, e, g, pose[:2])
    return jax.vmap(jax.vmap(one))(records.episode, records.goal_index, records.pose)


def segment_bearing(actor: Actor, env_params: EnvParams, records: StepRecord) -> jnp.ndarray:
    """(T, B) radians: the shortest path's direction from each recorded pose to its current goal,
    relative to the recorded yaw (`geodesic.best_heading_offset`, the expert's own settings)."""
    cfg = actor.env.expert_config()
    fields = env_params.pool.fields
    one = lambda e, g, pose: geodesic.best_heading_offset(fields[e, g], pose, cfg)
    return jax.vmap(jax.vmap(one))(records.episode, records.goal_index, records.pose)


def roll_columns(image, shift):
    """image (H, W, C) rolled by `shift` () int columns: the panorama seen `shift` column steps
    further round (a free 360° rotation of a cylindrical panorama)."""
    return jnp.roll(image, shift, axis=1)


def augment_goal_yaw(env_params: EnvParams, key) -> EnvParams:
    """The params with every goal panorama (P, K, H, W, ·) rolled by its own uniform column shift."""
    num_episodes, max_goals, _, width = env_params.goal_rgb.shape[:4]
    shifts = jax.random.randint(key, (num_episodes, max_goals), 0, width)
    roll = jax.vmap(jax.vmap(roll_columns))
    return env_params.replace(goal_rgb=roll(env_params.goal_rgb, shifts), goal_depth=roll(env_params.goal_depth, shifts))


def class_weights(labels, stop_weight: float):
    """(T, B) float32 loss weights of labels (T, B): `stop_weight` on STOP labels, 1 elsewhere."""
    return jnp.where(labels == STOP, jnp.float32(stop_weight), jnp.float32(1.0))


def previous_action_dropout(key, shape, rate: float):
    """(T, B) bool, True where a step's previous action is hidden from the policy (probability
    ``rate``, independently per step); None when rate is 0, so the replay is unchanged."""
    if rate == 0:
        return None
    return jax.random.bernoulli(key, rate, shape)
