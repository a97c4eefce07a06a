"""Behaviour cloning from the shortest-path expert run inside the vmapped env (REFERENCE §10.2).

The expert walks one continuous stream of pool episodes per env (`imitation.warm_start` gives the
streams random phases); each update replays the stream's next `clip_len` steps through the policy
with gradients (teacher forcing: the previous action fed to the policy is the expert's).  A clip
starts wherever its episode stands, with the memory, the LSTM and the time index reset at its first
step as the reference does at a random demo offset; envs that finish an episode inside the clip
auto-reset and the replay resets them again at the new episode's first step.  Demos are generated
on the fly instead of read from disk.  STOP labels can be up-weighted (`stop_weight`), and every
update sees the goal panoramas at a fresh random yaw (`goal_yaw_augment`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from memonav_jax.acting import imitation
from memonav_jax.acting.actor import Actor
from memonav_jax.agent import policy
from memonav_jax.config import BCConfig, DAggerConfig
from memonav_jax.env import metrics as env_metrics
from memonav_jax.env.geodesic import STOP
from memonav_jax.env.navenv import EnvParams, NavState
from memonav_jax.train import losses
from memonav_jax.train.state import TrainState, apply_gradients, clipped_adam


def bc_optimizer(cfg: BCConfig) -> optax.GradientTransformation:
    return clipped_adam(cfg.max_grad_norm, cfg.lr, vis_lr_scale=cfg.vis_lr_scale)


def imitation_parts(out, labels, records, stop_weight: float, stop_calibrated: bool = False,
                    distance_loss: str = "mse") -> dict:
    """Class-weighted CE of outputs (T, B, ...) against expert labels (T, B), the auxiliary losses,
    accuracy, per-action accuracy (acc/...) and the STOP share of the labels.  stop_calibrated: the
    weighted CE sees the logits plus log(stop_weight) at STOP (see `BCConfig`); distance_loss: the
    target-distance head's loss (`AgentConfig.distance_loss`)."""
    weight = imitation.class_weights(labels, stop_weight)
    ones = jnp.ones_like(records.reward)
    seen = losses.stop_adjusted(out.logits, stop_weight) if stop_calibrated else out.logits
    parts = {"action_ce": losses.behaviour_cloning_loss(seen, labels, weight),
             "action_ce_unweighted": losses.behaviour_cloning_loss(out.logits, labels, ones)}
    parts["have_been"], parts["distance"] = losses.auxiliary_losses(
        out.have_been_logit, out.distance_logit, records.have_been, records.target_score, ones, distance_loss)
    parts["accuracy"] = (jnp.argmax(out.logits, -1) == labels).mean()
    parts["stop_share"] = (labels == STOP).mean()
    parts.update(env_metrics.per_action_accuracy(out.logits, labels, ones > 0))
    parts.update(env_metrics.change_accuracy(out.logits, labels, records.action, records.episode_start))
    return parts


def stop_parts(actor: Actor, env_params: EnvParams, records, out, stopped) -> dict:
    """`metrics.stop_diagnostics` (stop/...) of the policy's P(STOP) and the target-distance head's
    estimate along a segment (T, B): out the `PolicyOutput` (T, B, ...); stopped (T, B) bool, where
    STOP was the action that counts as chosen."""
    distance = imitation.segment_distance(actor, env_params, records)
    stop_prob = jax.lax.stop_gradient(jax.nn.softmax(out.logits)[..., STOP])
    closeness = jax.lax.stop_gradient(jax.nn.sigmoid(out.distance_logit))
    return env_metrics.stop_diagnostics(stop_prob, stopped, distance, actor.env.config.success_distance,
                                        jnp.ones_like(stopped, bool), closeness)


def bc_loss(params, state: TrainState, actor: Actor, cfg: BCConfig | DAggerConfig, env_params: EnvParams, start,
            records, key, train: bool = True):
    """The BC objective of a clip (T, B): weighted CE + aux_coef · (have-been + distance)
    + bearing_coef · bearing.  With cfg.prev_action_dropout (and train) the policy does not see
    the previous action at a random share of the steps.  cfg: the section whose loss settings
    (stop_weight, stop_calibrated, aux_coef, bearing_coef, vis_lr_scale, prev_action_dropout) apply."""
    variables = {"params": params, "batch_stats": state.batch_stats}
    hidden = imitation.previous_action_dropout(jax.random.fold_in(key, 1), records.action.shape,
                                               cfg.prev_action_dropout if train else 0.0)
    out = actor.replay(variables, env_params, start, records, key, train=train, loc_variables=state.loc_variables,
                       train_vis=cfg.vis_lr_scale > 0, drop_prev=hidden)
    parts = imitation_parts(out, records.action, records, cfg.stop_weight, cfg.stop_calibrated,
                            actor.cfg.distance_loss)
    parts.update(stop_parts(actor, env_params, records, out, jnp.argmax(out.logits, -1) == STOP))
    total = parts["action_ce"] + cfg.aux_coef * (parts["have_been"] + parts["distance"])
    return total + bearing_term(parts, actor, env_params, records, out, cfg.bearing_coef), parts


def bearing_term(parts: dict, actor: Actor, env_params: EnvParams, records, out, coef: float):
    """coef · the bearing loss of a segment (T, B).  With the agent's bearing head the loss is logged in
    parts["bearing"] even at coef 0 (then it adds no gradient), so how well the policy's state tells
    the path's direction is measured on every segment; 0 without the head or at coef 0."""
    if not actor.cfg.bearing_head:
        return 0.0
    loss = losses.bearing_loss(out.bearing, imitation.segment_bearing(actor, env_params, records))
    parts["bearing"] = loss
    return coef * loss if coef else 0.0


def initial_streams(actor: Actor, cfg: BCConfig, env_params: EnvParams, key) -> NavState:
    """The expert streams of `cfg.num_envs` envs at random phases (up to one clip)."""
    return imitation.warm_start(actor, env_params, key, cfg.num_envs, cfg.clip_len if cfg.random_phase else 0)


def bc_update(actor: Actor, cfg: BCConfig, env_params: EnvParams, state: TrainState, streams: NavState):
    """One BC update on the next clip of every expert stream. Returns (state, streams, metrics)."""
    key, k_aug, k_loss = jax.random.split(state.key, 3)
    start = actor.shard(policy.initial_agent_state(actor.cfg, cfg.num_envs))
    state = state.replace(batch_stats=actor.updated_input_stats(state.batch_stats, actor.observation(streams)))
    streams, records, stats = imitation.expert_clip(actor, state.loc_variables, env_params, streams, cfg.clip_len)
    seen = imitation.augment_goal_yaw(env_params, k_aug) if cfg.goal_yaw_augment else env_params
    grads, parts = jax.grad(bc_loss, has_aux=True)(state.params, state, actor, cfg, seen, start, records, k_loss)
    parts["grad_norm"] = optax.tree_utils.tree_norm(grads)
    state = apply_gradients(state, grads, bc_optimizer(cfg))
    metrics = {f"bc/{k}": v for k, v in parts.items()}
    metrics["bc/expert_success"] = stats.success / jnp.maximum(stats.count, 1.0)
    return state.replace(update=state.update + 1, key=key), streams, metrics


def clip_ce(actor: Actor, cfg: BCConfig, env_params: EnvParams, state: TrainState, key) -> jnp.ndarray:
    """Unweighted CE (no dropout, no gradient) on one fresh random-phase clip of `env_params`' pool."""
    k_start, k_loss = jax.random.split(key)
    streams = imitation.warm_start(actor, env_params, k_start, cfg.num_envs, cfg.clip_len)
    _, records, _ = imitation.expert_clip(actor, state.loc_variables, env_params, streams, cfg.clip_len)
    start = actor.shard(policy.initial_agent_state(actor.cfg, cfg.num_envs))
    _, parts = bc_loss(state.params, state, actor, cfg, env_params, start, records, k_loss, train=False)
    return parts["action_ce_unweighted"]
