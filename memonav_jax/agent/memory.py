"""Fixed-capacity topological graph memory (the STM), jittable and vmappable.

(Skeleton: the data type is fixed here; the functions are being written.)
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct


@struct.dataclass
class GraphMemory:
    """The map of one env (add a leading batch axis B to every field for a batch).

    Fields (M = capacity, D = F_loc embedding size):
      features:   (M, D) float32, L2-normalised F_loc embeddings of the nodes.
      valid:      (M,) bool, slot holds a node.
      adjacency:  (M, M) bool, symmetric, no self-loops, False on invalid slots.
      last_visit: (M,) int32, step of the last localisation at the node.
      current:    () int32, index of the node the agent is localised at.
      forgotten:  (M,) bool, masked out by the forgetting module (always False on invalid slots).
    """

    features: jnp.ndarray
    valid: jnp.ndarray
    adjacency: jnp.ndarray
    last_visit: jnp.ndarray
    current: jnp.ndarray
    forgotten: jnp.ndarray
