"""Contrastive pretraining of the localisation encoder F_loc on rendered panoramas.

The reference's recipe is unpublished (REFERENCE.md §4a); ours: an anchor panorama at a random
free pose of a random training scene, its positive at the same place seen from another heading
and up to `max_offset` metres away, every other pair in the batch a negative; symmetric InfoNCE
with temperature `temperature`.  Validation: place-recognition recall@1 on val scenes — each
query's nearest database embedding (cosine) must be its own positive.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct

from memonav_jax.config import PretrainConfig
from memonav_jax.env import render
from memonav_jax.env.scenes.scene import GRID_CELL, Scene, scene_at


@struct.dataclass
class PretrainState:
    """F_loc variables, optimiser state, update count and key."""

    variables: dict
    opt_state: optax.OptState
    update: jnp.ndarray
    key: jnp.ndarray


def random_free_position(free, key):
    """A uniformly random position (2,) inside a free cell of a (G, G) grid."""
    k_cell, k_jit = jax.random.split(key)
    logits = jnp.where(free.ravel(), 0.0, -jnp.inf)
    cell = jax.random.categorical(k_cell, logits)
    ij = jnp.stack([cell // free.shape[1], cell % free.shape[1]]).astype(jnp.float32)
    return (ij + jax.random.uniform(k_jit, (2,))) * GRID_CELL


def is_free(free, xy):
    ij = jnp.clip(jnp.floor(xy / GRID_CELL).astype(jnp.int32), 0, free.shape[0] - 1)
    return free[ij[0], ij[1]]


def view_pair(bank: Scene, key, max_offset: float):
    """(scene index, anchor pose (3,), positive pose (3,)) at one random place of a random scene."""
    k_scene, k_pos, k_off, k_yaw = jax.random.split(key, 4)
    scene_index = jax.random.randint(k_scene, (), 0, bank.box_valid.shape[0])
    free = bank.free[scene_index]
    xy = random_free_position(free, k_pos)
    offset = jax.random.uniform(k_off, (2,), minval=-max_offset, maxval=max_offset)
    xy2 = jnp.where(is_free(free, xy + offset), xy + offset, xy)
    yaws = jax.random.uniform(k_yaw, (2,), minval=-jnp.pi, maxval=jnp.pi)
    return scene_index, jnp.append(xy, yaws[0]), jnp.append(xy2, yaws[1])


def render_pairs(bank: Scene, key, batch: int, max_offset: float, pano: render.PanoramaConfig):
    """Rendered anchor and positive batches: two tuples (rgb (N,H,W,3), depth (N,H,W,1))."""
    scene_index, anchor, positive = jax.vmap(view_pair, in_axes=(None, 0, None))(
        bank, jax.random.split(key, batch), max_offset)
    draw = jax.vmap(lambda i, p: render.render_panorama(scene_at(bank, i), p, pano))
    return draw(scene_index, anchor), draw(scene_index, positive)


def info_nce(z1, z2, temperature: float):
    """Symmetric InfoNCE of unit embeddings (N, D): pair i is the positive of i."""
    logits = z1 @ z2.T / temperature
    labels = jnp.arange(z1.shape[0])
    ce = optax.softmax_cross_entropy_with_integer_labels
    return 0.5 * (ce(logits, labels).mean() + ce(logits.T, labels).mean())


def recall_at_1(z_query, z_database) -> jnp.ndarray:
    """Fraction of queries whose most similar database entry is their own positive."""
    return (jnp.argmax(z_query @ z_database.T, axis=1) == jnp.arange(z_query.shape[0])).mean()


def pretrain_update(net, optimizer, cfg: PretrainConfig, pano, bank: Scene, state: PretrainState):
    """One contrastive step. Returns (state, metrics)."""
    key, k_data = jax.random.split(state.key)
    (rgb1, d1), (rgb2, d2) = render_pairs(bank, k_data, cfg.batch, cfg.max_offset, pano)

    def loss_fn(variables):
        z1, z2 = net.apply(variables, rgb1, d1), net.apply(variables, rgb2, d2)
        return info_nce(z1, z2, cfg.temperature), recall_at_1(z1, z2)

    (loss, recall), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.variables)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.variables)
    state = PretrainState(optax.apply_updates(state.variables, updates), opt_state, state.update + 1, key)
    return state, {"pretrain/loss": loss, "pretrain/batch_recall": recall}


def evaluate_recall(net, variables, cfg: PretrainConfig, pano, bank: Scene, key) -> jnp.ndarray:
    """Place-recognition recall@1 over `cfg.eval_queries` query/positive pairs of `bank`."""
    (rgb1, d1), (rgb2, d2) = render_pairs(bank, key, cfg.eval_queries, cfg.max_offset, pano)
    return recall_at_1(net.apply(variables, rgb1, d1), net.apply(variables, rgb2, d2))
