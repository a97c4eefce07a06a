"""Behaviour cloning from the shortest-path expert run inside the vmapped env (REFERENCE §10.2).

Each update starts every env on a fresh pool episode with an empty memory, lets the expert act for
`clip_len` steps (teacher forcing: the previous action fed to the policy is the expert's), then
replays the clip through the policy with gradients.  Envs that finish an episode inside the clip
auto-reset, and the replay resets their memory and LSTM at the new episode's first step.
Departure from the reference: clips start at episode starts (the reference picks a random offset
inside a stored demo but also resets the graph at the clip start, so the memory seen is the same
kind); demos are generated on the fly instead of read from disk.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from memonav_jax.acting.actor import Actor
from memonav_jax.agent import policy
from memonav_jax.config import BCConfig
from memonav_jax.env.navenv import EnvParams
from memonav_jax.train import losses
from memonav_jax.train.state import TrainState, apply_gradients


def bc_optimizer(cfg: BCConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr))


def bc_loss(params, state: TrainState, actor: Actor, cfg: BCConfig, env_params: EnvParams, start, records, key):
    variables = {"params": params, "batch_stats": state.batch_stats}
    out = actor.replay(variables, env_params, start, records, key, train=True)
    weight = jnp.ones_like(records.reward)
    parts = {"action_ce": losses.behaviour_cloning_loss(out.logits, records.action, weight)}
    parts["have_been"], parts["distance"] = losses.auxiliary_losses(
        out.have_been_logit, out.distance_logit, records.have_been, records.target_score, weight)
    parts["accuracy"] = (jnp.argmax(out.logits, -1) == records.action).mean()
    total = parts["action_ce"] + cfg.aux_coef * (parts["have_been"] + parts["distance"])
    return total, parts


def bc_update(actor: Actor, cfg: BCConfig, env_params: EnvParams, state: TrainState):
    """One BC update on `cfg.num_envs` fresh expert clips. Returns (state, metrics)."""
    key, k_reset, k_loss = jax.random.split(state.key, 3)
    env_state = actor.reset(env_params, k_reset, cfg.num_envs)
    start = actor.shard(policy.initial_agent_state(actor.cfg, cfg.num_envs))
    state = state.replace(batch_stats=actor.updated_input_stats(state.batch_stats, env_state.obs))
    _, records, stats = actor.expert_segment(state.loc_variables, env_params, env_state, cfg.clip_len)
    grads, parts = jax.grad(bc_loss, has_aux=True)(state.params, state, actor, cfg, env_params, start, records, k_loss)
    parts["grad_norm"] = optax.global_norm(grads)
    state = apply_gradients(state, grads, bc_optimizer(cfg))
    metrics = {f"bc/{k}": v for k, v in parts.items()}
    metrics["bc/expert_success"] = stats.success / jnp.maximum(stats.count, 1.0)
    return state.replace(update=state.update + 1, key=key), metrics
