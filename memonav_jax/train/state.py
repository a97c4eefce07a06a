"""The train state pytree and the optimisers of the stages."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct


@struct.dataclass
class TrainState:
    """Everything a stage updates, as one pytree (what checkpoints hold, with the config).

    params / batch_stats: the policy's Flax collections; opt_state: optax state of `params`;
    loc_variables: the frozen F_loc variables; update: int32 updates done in this stage;
    key: PRNG key.
    """

    params: dict
    batch_stats: dict
    opt_state: optax.OptState
    loc_variables: dict
    update: jnp.ndarray
    key: jnp.ndarray

    @property
    def variables(self) -> dict:
        return {"params": self.params, "batch_stats": self.batch_stats}


def new_train_state(variables: dict, loc_variables: dict, optimizer: optax.GradientTransformation, key) -> TrainState:
    """A fresh state for a stage: optimiser initialised on `variables['params']`."""
    params = variables["params"]
    return TrainState(
        params=params, batch_stats=variables.get("batch_stats", {}), opt_state=optimizer.init(params),
        loc_variables=loc_variables, update=jnp.int32(0), key=key,
    )


def clipped_adam(max_grad_norm: float, lr: float, eps: float = 1e-8,
                 vis_lr_scale: float = 1.0) -> optax.GradientTransformation:
    """Adam after global-norm clipping, over the parameters raveled into one vector: the update
    compiles to a few large kernels instead of a dozen per parameter array (hundreds of arrays).

    vis_lr_scale: F_vis's (params["visual_encoder"]) learning rate as a share of `lr`; 0 freezes
    it (its gradients are dropped before the clipping, so they take no share of the norm)."""
    adam = optax.flatten(optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(lr, eps=eps)))
    if vis_lr_scale == 1.0:
        return adam
    if vis_lr_scale == 0.0:
        return optax.chain(scale_visual_encoder(0.0), adam)
    return optax.chain(adam, scale_visual_encoder(vis_lr_scale))


def scale_visual_encoder(factor: float) -> optax.GradientTransformation:
    """Multiplies the updates of params["visual_encoder"] (F_vis) by `factor`, the rest unchanged."""

    def update(updates, state, params=None):
        if "visual_encoder" not in updates:
            return updates, state
        scaled = jax.tree_util.tree_map(lambda u: u * jnp.asarray(factor, u.dtype), updates["visual_encoder"])
        return {**updates, "visual_encoder": scaled}, state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def apply_gradients(state: TrainState, grads, optimizer: optax.GradientTransformation) -> TrainState:
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    return state.replace(params=optax.apply_updates(state.params, updates), opt_state=opt_state)


def all_finite(tree) -> jnp.ndarray:
    """True when every leaf of `tree` is finite (used to stop on NaN before saving)."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)
