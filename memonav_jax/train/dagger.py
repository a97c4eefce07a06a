"""On-policy imitation (DAgger): the learner acts, the in-env expert labels every visited state.

Each update continues every env's rollout for `rollout_len` steps (actuation noise on when the job
gives this stage a noisy env, as at evaluation).  Per step and env the expert's action is executed
with probability β (`beta_at`, linear from `beta_start` to `beta_end` over `beta_updates`), else the
policy's sampled action; a wrong learner STOP is handled by `wrong_stop` and counted.  The memory,
the LSTM and the previous-action input are built from the executed (the learner's own) trajectory.
The loss is the class-weighted CE against the expert's labels, the auxiliary losses, and the
critic's squared error against these rollouts' GAE returns, so PPO starts with a trained value head.

With `rehearsal_envs` > 0 each update also replays the next clip of that many expert streams (BC's
random-phase clips, `rollout_len` steps) and adds `rehearsal_coef` × their BC loss: on-policy
labels alone pull the policy away from the expert's paths it learnt in BC.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct

from memonav_jax.acting import imitation
from memonav_jax.acting.actor import Actor, RolloutCarry
from memonav_jax.agent import policy
from memonav_jax.config import DAggerConfig
from memonav_jax.env.geodesic import STOP
from memonav_jax.env.navenv import EnvParams, NavState
from memonav_jax.train import bc, losses
from memonav_jax.train.ppo import episode_metrics
from memonav_jax.train.state import TrainState, apply_gradients, clipped_adam


REHEARSAL_KEY_ID = 7  # folded into the update's loss key


@struct.dataclass
class DAggerCarry:
    """rollout: the learner's envs (B = num_envs), carried across updates; streams: the expert
    streams replayed as BC clips (B = rehearsal_envs), None without rehearsal."""

    rollout: RolloutCarry
    streams: NavState | None = None


def rehearsal_streams(actor: Actor, cfg: DAggerConfig, env_params: EnvParams, key) -> NavState | None:
    """`rehearsal_envs` expert streams at random phases (up to one clip); None without rehearsal."""
    if not cfg.rehearsal_envs:
        return None
    return imitation.warm_start(actor, env_params, jax.random.fold_in(key, REHEARSAL_KEY_ID), cfg.rehearsal_envs,
                                cfg.rollout_len)


def initial_carry(actor: Actor, cfg: DAggerConfig, env_params: EnvParams, key) -> DAggerCarry:
    """The learner's `num_envs` fresh envs and, with rehearsal, its expert streams."""
    return DAggerCarry(rollout=actor.initial_carry(env_params, key, cfg.num_envs),
                       streams=rehearsal_streams(actor, cfg, env_params, key))


def dagger_optimizer(cfg: DAggerConfig) -> optax.GradientTransformation:
    return clipped_adam(cfg.max_grad_norm, cfg.lr, vis_lr_scale=cfg.vis_lr_scale)


def beta_at(cfg: DAggerConfig, update) -> jnp.ndarray:
    """() β of update `update` (0-based): beta_start → beta_end linearly over beta_updates, then flat."""
    frac = jnp.clip(jnp.asarray(update, jnp.float32) / max(cfg.beta_updates, 1), 0.0, 1.0)
    return jnp.float32(cfg.beta_start) + frac * jnp.float32(cfg.beta_end - cfg.beta_start)


def dagger_loss(params, state: TrainState, actor: Actor, cfg: DAggerConfig, env_params: EnvParams, start,
                segment: imitation.LabelledSegment, returns, key):
    """Weighted CE against the expert labels + aux + value_coef · ½ (V − return)² over (T, B)."""
    variables = {"params": params, "batch_stats": state.batch_stats}
    hidden = imitation.previous_action_dropout(jax.random.fold_in(key, 1), segment.records.action.shape,
                                               cfg.prev_action_dropout)
    out = actor.replay(variables, env_params, start, segment.records, key, train=True, remat=cfg.remat,
                       loc_variables=state.loc_variables, train_vis=cfg.vis_lr_scale > 0, drop_prev=hidden)
    parts = bc.imitation_parts(out, segment.expert_action, segment.records, cfg.stop_weight, cfg.stop_calibrated,
                               actor.cfg.distance_loss)
    parts.update(bc.stop_parts(actor, env_params, segment.records, out, segment.learner_action == STOP))
    parts["value"] = 0.5 * jnp.square(out.value - returns).mean()
    total = (parts["action_ce"] + cfg.value_coef * parts["value"]
             + cfg.aux_coef * (parts["have_been"] + parts["distance"]))
    return total + bc.bearing_term(parts, actor, env_params, segment.records, out, cfg.bearing_coef), parts


def rehearsal_gradient(actor: Actor, cfg: DAggerConfig, env_params: EnvParams, state: TrainState,
                       streams: NavState, key):
    """The gradient of BC's loss (`bc.bc_loss` with this section's loss settings) on the streams'
    next clip (T = rollout_len, B = rehearsal_envs). Returns (grads, streams, parts)."""
    start = actor.shard(policy.initial_agent_state(actor.cfg, cfg.rehearsal_envs))
    streams, records, _ = imitation.expert_clip(actor, state.loc_variables, env_params, streams, cfg.rollout_len)
    grads, parts = jax.grad(bc.bc_loss, has_aux=True)(state.params, state, actor, cfg, env_params, start, records,
                                                      key)
    return grads, streams, parts


def dagger_update(actor: Actor, cfg: DAggerConfig, env_params: EnvParams, state: TrainState, carry: DAggerCarry):
    """One DAgger update. Returns (state, carry, metrics dict of scalars with 'dagger/...' keys)."""
    key, k_roll, k_loss = jax.random.split(state.key, 3)
    beta = beta_at(cfg, state.update)
    start = carry.rollout.agent_state
    state = state.replace(batch_stats=actor.updated_input_stats(
        state.batch_stats, actor.observation(carry.rollout.env_state)))
    rollout, segment, stats, last_value = imitation.learner_segment(
        actor, state.variables, state.loc_variables, env_params, carry.rollout, k_roll, cfg.rollout_len, beta,
        cfg.wrong_stop)
    rec = segment.records
    _, returns = losses.gae(rec.reward, rec.value, rec.done, last_value, cfg.gamma, cfg.gae_lambda)
    grads, parts = jax.grad(dagger_loss, has_aux=True)(state.params, state, actor, cfg, env_params, start,
                                                       segment, returns, k_loss)
    streams = carry.streams
    if cfg.rehearsal_envs:
        rehearsal, streams, rehearsed = rehearsal_gradient(actor, cfg, env_params, state, streams,
                                                           jax.random.fold_in(k_loss, REHEARSAL_KEY_ID))
        grads = jax.tree_util.tree_map(lambda g, r: g + cfg.rehearsal_coef * r, grads, rehearsal)
        parts.update({f"rehearsal/{k}": v for k, v in rehearsed.items()})
    parts["grad_norm"] = optax.tree_utils.tree_norm(grads)
    state = apply_gradients(state, grads, dagger_optimizer(cfg))
    metrics = {f"dagger/{k}": v for k, v in parts.items()}
    metrics["dagger/beta"] = beta
    metrics["dagger/wrong_stops"] = segment.wrong_stop.sum().astype(jnp.float32)
    metrics["dagger/expert_executed"] = (rec.action == segment.expert_action).mean()
    episodes = episode_metrics(stats, rec, actor.env.config.motion.forward_m)
    metrics.update({k.replace("train/", "dagger/"): v for k, v in episodes.items()})
    carry = DAggerCarry(rollout=actor.shard(rollout), streams=streams)
    return state.replace(update=state.update + 1, key=key), carry, metrics
