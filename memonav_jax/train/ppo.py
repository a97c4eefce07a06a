"""One recurrent PPO update as a pure function: rollout → GAE → epochs × minibatches over envs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from memonav_jax.acting.actor import Actor, RolloutCarry
from memonav_jax.config import PPOConfig
from memonav_jax.env.navenv import EnvParams
from memonav_jax.train import losses
from memonav_jax.train.state import TrainState, apply_gradients


def ppo_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr, eps=cfg.adam_eps))


def ppo_loss(params, state: TrainState, actor: Actor, cfg: PPOConfig, env_params: EnvParams,
             start, records, advantages, returns, key):
    """Total PPO loss of a minibatch of env sequences (T, b) and its parts."""
    variables = {"params": params, "batch_stats": state.batch_stats}
    out = actor.replay(variables, env_params, start, records, key, train=True, remat=cfg.remat)
    parts = losses.ppo_losses(out.logits, out.value, records.action, records.log_prob, records.value,
                              advantages, returns, cfg.clip)
    weight = jnp.ones_like(records.reward)
    parts["have_been"], parts["distance"] = losses.auxiliary_losses(
        out.have_been_logit, out.distance_logit, records.have_been, records.target_score, weight)
    total = (parts["policy"] + cfg.value_coef * parts["value"] - cfg.entropy_coef * parts["entropy"]
             + cfg.aux_coef * (parts["have_been"] + parts["distance"]))
    return total, parts


def ppo_update(actor: Actor, cfg: PPOConfig, env_params: EnvParams, state: TrainState, carry: RolloutCarry):
    """One update. Returns (state, carry, metrics dict of scalars with 'train/...' keys)."""
    optimizer = ppo_optimizer(cfg)
    key, k_roll, k_epochs = jax.random.split(state.key, 3)
    start = carry.agent_state
    state = state.replace(batch_stats=actor.updated_input_stats(state.batch_stats, carry.env_state.obs))
    carry, records, stats, last_value = actor.policy_segment(
        state.variables, state.loc_variables, env_params, carry, k_roll, cfg.rollout_len)
    advantages, returns = losses.gae(records.reward, records.value, records.done, last_value, cfg.gamma, cfg.gae_lambda)
    advantages = losses.normalise(advantages)
    num_envs = records.action.shape[1]
    grad_fn = jax.grad(ppo_loss, has_aux=True)

    def minibatch(st, xs):
        env_idx, k = xs
        take = lambda x: x[:, env_idx]
        mb_start = jax.tree_util.tree_map(lambda x: x[env_idx], start)
        grads, parts = grad_fn(st.params, st, actor, cfg, env_params, mb_start,
                               jax.tree_util.tree_map(take, records), take(advantages), take(returns), k)
        parts["grad_norm"] = optax.global_norm(grads)
        return apply_gradients(st, grads, optimizer), parts

    def epoch(st, k):
        k_perm, k_mb = jax.random.split(k)
        order = jax.random.permutation(k_perm, num_envs).reshape(cfg.minibatches, -1)
        return jax.lax.scan(minibatch, st, (order, jax.random.split(k_mb, cfg.minibatches)))

    state, parts = jax.lax.scan(epoch, state, jax.random.split(k_epochs, cfg.epochs))
    metrics = {f"train/{k}": v.mean() for k, v in parts.items()}
    metrics.update(episode_metrics(stats, records))
    return state.replace(update=state.update + 1, key=key), actor.shard(carry), metrics


def episode_metrics(stats, records) -> dict:
    """Slash-namespaced means over the episodes that ended in the segment."""
    n = jnp.maximum(stats.count, 1.0)
    return {
        "train/episodes": stats.count,
        "train/success": stats.success / n,
        "train/spl": stats.spl / n,
        "train/progress": stats.progress / n,
        "train/episode_steps": stats.steps / n,
        "train/reward": records.reward.mean(),
    }
