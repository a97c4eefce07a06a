"""Goal embeddings computed once per distinct goal instead of once per step.

A goal panorama stays the same for many steps, so F_vis need not see it at every step:

* `pool_goal_embeddings`: during a rollout the parameters are fixed, so a table of every pool
  goal's embedding (P, K, D), computed once per update, gives exactly the per-step e_goal.
* `segment_goal_embeddings`: in the gradient replay of a segment (T, B), the distinct goals of the
  segment are encoded once (with gradients) and gathered per step.  They are encoded in chunks of
  `capacity` panoramas; a chunk past the segment's distinct goals is skipped at run time, so a
  segment with more distinct goals than `capacity` costs more chunks but stays exact, and F_vis
  is compiled once (one chunk body), not once per case.

`encode(rgb (N, H, W, 3) uint8, depth (N, H, W, 1)) -> (N, D)` is F_vis with bound variables,
e.g. `functools.partial(policy.encode_panoramas, variables, cfg)`.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

Encode = Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray]


@struct.dataclass
class GoalTable:
    """Every pool goal's embeddings for one rollout of fixed parameters: `embedding` (P, K, D),
    F_vis's e_goal; `loc` (P, K, D), F_loc's embedding where agent.goal_match reads it, else None."""

    embedding: jnp.ndarray
    loc: jnp.ndarray | None = None


def table_pays(goal_rgb: jnp.ndarray, steps: int, batch: int) -> bool:
    """Whether embedding every pool goal (P·K panoramas, goal_rgb (P, K, ...)) once costs no more
    than embedding each of `steps` × `batch` decisions' goals."""
    num_episodes, max_goals = goal_rgb.shape[:2]
    return num_episodes * max_goals <= steps * batch


def pool_goal_embeddings(encode: Encode, goal_rgb: jnp.ndarray, goal_depth: jnp.ndarray,
                         chunk: int = 512) -> jnp.ndarray:
    """Embeddings of every goal panorama, goal_rgb (P, K, H, W, 3), goal_depth (P, K, H, W, 1)
    -> (P, K, D) float32, without gradient, `chunk` panoramas at a time."""
    num_episodes, max_goals = goal_rgb.shape[:2]
    rgb, depth = _flat(goal_rgb), _flat(goal_depth)
    total = rgb.shape[0]
    chunk = min(chunk, total)
    padded = -(-total // chunk) * chunk
    index = jnp.minimum(jnp.arange(padded), total - 1).reshape(-1, chunk)
    emb = jax.lax.map(lambda idx: encode(rgb[idx], depth[idx]), index)
    emb = jax.lax.stop_gradient(emb.reshape(padded, -1)[:total])
    return emb.reshape(num_episodes, max_goals, -1)


def segment_goal_embeddings(encode: Encode, goal_rgb: jnp.ndarray, goal_depth: jnp.ndarray,
                            episode: jnp.ndarray, goal_index: jnp.ndarray, capacity: int) -> jnp.ndarray:
    """e_goal (T, B, D) of each step of a segment whose steps chase goal `goal_index` (T, B) of
    pool episode `episode` (T, B); differentiable in `encode`'s variables.

    The distinct goals are encoded `capacity` at a time (rematerialised); chunks beyond their count
    are skipped at run time.
    """
    max_goals = goal_rgb.shape[1]
    rgb, depth = _flat(goal_rgb), _flat(goal_depth)
    ids = (episode * max_goals + goal_index).astype(jnp.int32)
    flat = ids.reshape(-1)
    capacity = min(capacity, flat.shape[0])
    chunks = -(-flat.shape[0] // capacity)
    unique, inverse = jnp.unique(flat, size=chunks * capacity, fill_value=flat[0], return_inverse=True)
    count = count_distinct(flat)
    dim = jax.eval_shape(encode, rgb[:capacity], depth[:capacity]).shape[-1]

    def chunk(start):
        rows = jax.lax.dynamic_slice_in_dim(unique, start, capacity)
        skipped = lambda _: jnp.zeros((capacity, dim), jnp.float32)
        encoded = lambda _: encode(rgb[rows], depth[rows]).astype(jnp.float32)
        return jax.lax.cond(start < count, encoded, skipped, None)

    starts = jnp.arange(chunks, dtype=jnp.int32) * capacity
    embeddings = jax.lax.map(jax.checkpoint(chunk), starts).reshape(chunks * capacity, dim)
    return embeddings[inverse.reshape(-1)].reshape(*ids.shape, dim)


def count_distinct(values: jnp.ndarray) -> jnp.ndarray:
    """Number of distinct entries of an int array (N,) -> () int32."""
    ordered = jnp.sort(values)
    return 1 + jnp.sum(ordered[1:] != ordered[:-1]).astype(jnp.int32)


def _flat(images: jnp.ndarray) -> jnp.ndarray:
    return images.reshape(-1, *images.shape[2:])
