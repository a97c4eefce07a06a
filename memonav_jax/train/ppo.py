"""One recurrent PPO update as a pure function: rollout → GAE → epochs × minibatches over envs.

Options that let PPO take over from imitation: the first `value_warmup_updates` updates train only
the critic head (policy, entropy and auxiliary terms off, every other gradient zeroed); the value
loss is clipped at `value_clip` in the returns' units; with `expert_coef` > 0 the rollout also
records the in-env expert's label at every visited state and the loss adds their cross-entropy,
weighted by expert_coef decayed linearly to 0 over `expert_decay_updates`; with `stop_coef` > 0 it
adds the binary cross-entropy of the policy's P(STOP) against the expert's STOP, at a constant weight.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from memonav_jax.acting import imitation
from memonav_jax.acting.actor import Actor, RolloutCarry
from memonav_jax.config import PPOConfig
from memonav_jax.env.geodesic import STOP
from memonav_jax.env.navenv import EnvParams
from memonav_jax.evaluate import behaviour
from memonav_jax.train import bc, losses
from memonav_jax.train.state import TrainState, apply_gradients, clipped_adam


def ppo_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    return clipped_adam(cfg.max_grad_norm, cfg.lr, cfg.adam_eps, cfg.vis_lr_scale)


def ppo_loss(params, state: TrainState, actor: Actor, cfg: PPOConfig, env_params: EnvParams,
             start, records, advantages, returns, key, expert_action=None, expert_weight=0.0, warmup=False):
    """Total PPO loss of a minibatch of env sequences (T, b) and its parts.

    expert_action: optional (T, b) expert labels, their CE weighted by `expert_weight` ();
    warmup: () bool, the value loss alone."""
    variables = {"params": params, "batch_stats": state.batch_stats}
    out = actor.replay(variables, env_params, start, records, key, train=True, remat=cfg.remat,
                       loc_variables=state.loc_variables, train_vis=cfg.vis_lr_scale > 0)
    parts = losses.ppo_losses(out.logits, out.value, records.action, records.log_prob, records.value,
                              advantages, returns, cfg.clip, cfg.value_clip)
    parts.update(bc.stop_parts(actor, env_params, records, out, records.action == STOP))
    weight = jnp.ones_like(records.reward)
    parts["have_been"], parts["distance"] = losses.auxiliary_losses(
        out.have_been_logit, out.distance_logit, records.have_been, records.target_score, weight,
        actor.cfg.distance_loss)
    policy_terms = (parts["policy"] - cfg.entropy_coef * parts["entropy"]
                    + cfg.aux_coef * (parts["have_been"] + parts["distance"]))
    if expert_action is not None:
        policy_terms = policy_terms + expert_terms(parts, cfg, out.logits, expert_action, weight, expert_weight)
    total = cfg.value_coef * parts["value"] + jnp.where(warmup, 0.0, policy_terms)
    return total, parts


def expert_terms(parts: dict, cfg: PPOConfig, logits, expert_action, weight, expert_weight):
    """The loss terms against the expert's labels expert_action (T, b) at the visited states, logits
    (T, b, A), weight (T, b): expert_weight × the CE, plus cfg.stop_coef × the binary cross-entropy
    of P(STOP) against the expert's STOP; both are logged into `parts` -> ()."""
    parts["expert_ce"] = losses.behaviour_cloning_loss(logits, expert_action, weight)
    parts["stop_bce"] = losses.stop_binary_cross_entropy(logits, expert_action == STOP, weight)
    return expert_weight * parts["expert_ce"] + cfg.stop_coef * parts["stop_bce"]


def rollout(actor: Actor, cfg: PPOConfig, env_params: EnvParams, state: TrainState, carry: RolloutCarry, key):
    """The update's segment: (carry, records, expert labels or None, stats, last_value)."""
    if cfg.needs_expert_labels:
        carry, segment, stats, last_value = imitation.learner_segment(
            actor, state.variables, state.loc_variables, env_params, carry, key, cfg.rollout_len, 0.0, "end")
        return carry, segment.records, segment.expert_action, stats, last_value
    carry, records, stats, last_value = actor.policy_segment(
        state.variables, state.loc_variables, env_params, carry, key, cfg.rollout_len)
    return carry, records, None, stats, last_value


def ppo_update(actor: Actor, cfg: PPOConfig, env_params: EnvParams, state: TrainState, carry: RolloutCarry):
    """One update. Returns (state, carry, metrics dict of scalars with 'train/...' keys)."""
    optimizer = ppo_optimizer(cfg)
    key, k_roll, k_epochs = jax.random.split(state.key, 3)
    start = carry.agent_state
    warmup = state.update < cfg.value_warmup_updates
    expert_weight = losses.decayed(cfg.expert_coef, cfg.expert_decay_updates, state.update)
    state = state.replace(batch_stats=actor.updated_input_stats(state.batch_stats, actor.observation(carry.env_state)))
    carry, records, labels, stats, last_value = rollout(actor, cfg, env_params, state, carry, k_roll)
    advantages, returns = losses.gae(records.reward, records.value, records.done, last_value, cfg.gamma, cfg.gae_lambda)
    advantages = losses.normalise(advantages)
    num_envs = records.action.shape[1]
    grad_fn = jax.grad(ppo_loss, has_aux=True)

    def minibatch(st, xs):
        env_idx, k = xs
        take = lambda x: x[:, env_idx]
        mb_start = jax.tree_util.tree_map(lambda x: x[env_idx], start)
        mb_labels = None if labels is None else take(labels)
        grads, parts = grad_fn(st.params, st, actor, cfg, env_params, mb_start,
                               jax.tree_util.tree_map(take, records), take(advantages), take(returns), k,
                               mb_labels, expert_weight, warmup)
        grads = losses.zero_outside(grads, "critic", warmup)
        parts["grad_norm"] = optax.tree_utils.tree_norm(grads)
        return apply_gradients(st, grads, optimizer), parts

    def epoch(st, k):
        k_perm, k_mb = jax.random.split(k)
        order = jax.random.permutation(k_perm, num_envs).reshape(cfg.minibatches, -1)
        return jax.lax.scan(minibatch, st, (order, jax.random.split(k_mb, cfg.minibatches)))

    state, parts = jax.lax.scan(epoch, state, jax.random.split(k_epochs, cfg.epochs))
    metrics = {f"train/{k}": v.mean() for k, v in parts.items()}
    metrics.update(episode_metrics(stats, records, actor.env.config.motion.forward_m))
    metrics["train/value_warmup"] = warmup.astype(jnp.float32)
    metrics["train/expert_weight"] = expert_weight
    return state.replace(update=state.update + 1, key=key), actor.shard(carry), metrics


def episode_metrics(stats, records, forward_m: float) -> dict:
    """Slash-namespaced means over the episodes that ended in the segment, and the segment's action
    shares (`behaviour.segment_action_metrics`; `forward_m` the nominal forward step)."""
    n = jnp.maximum(stats.count, 1.0)
    shares = behaviour.segment_action_metrics(records.action, records.pose, records.done, forward_m)
    return {
        **{f"train/{k}": v for k, v in shares.items()},
        "train/episodes": stats.count,
        "train/success": stats.success / n,
        "train/spl": stats.spl / n,
        "train/progress": stats.progress / n,
        "train/episode_steps": stats.steps / n,
        "train/reward": records.reward.mean(),
    }
