"""Fixed-capacity topological graph memory (the STM), jittable and vmappable.

Every function acts on the memory of ONE env with static shapes (M slots × D features); the agent
vmaps them over its batch.  Nothing branches in Python on traced values, so under `vmap` every
env may take a different path in the same step.

Localisation follows the reference map builder (REFERENCE.md §3): cosine similarity (dot of unit
vectors) strictly above a threshold to the current node → stay; else the best match among the
other nodes → move there; else add a node.  Edges join consecutively localised distinct nodes.
The reference crashes when a node is added to a full map; our policy is documented in `localize`.

Forgetting follows MemoNav's "simple" module (REFERENCE.md §7.6): the ⌊p·N⌋ nodes with the
lowest goal-decoder attention are masked out, stickily; a node is restored when re-localised to
it, all nodes when the goal changes, and everything is cleared at an episode start.  Forgotten
nodes keep their slot, embedding and edges; `retained` / `retained_adjacency` give the masks the
network uses.
"""

from __future__ import annotations

import dataclasses
import numbers

import jax
import jax.numpy as jnp
from flax import struct

KIND_STAY = 0  # similar to the current node: only its time is refreshed
KIND_REVISIT = 1  # moved to another existing node (overwritten, edge added, restored)
KIND_NEW = 2  # added a node in the first free slot
KIND_REPLACED = 3  # map full: the least-recently-visited non-current node was reused
KIND_START = 4  # episode start (`step_memory` only): the map was cleared to node 0
OVERFLOW_POLICIES = ("replace_lru",)
_FLOOR_SLACK = 1e-4  # keeps ⌊p·N⌋ exact when float32 puts p·N just below an integer


@dataclasses.dataclass(frozen=True)
class MemoryConfig:
    """Settings of the graph memory (hashable: pass it as a static argument to `jax.jit`).

    capacity:        M, number of node slots (≥ 2 so that overflow has a node to replace).
    threshold:       cosine similarity a match must strictly exceed, in [-1, 1].
    forget_fraction: p in [0, 1]; `forget_lowest` masks ⌊p·N⌋ of the N nodes.
    overflow:        policy when a node must be added to a full map; only "replace_lru".
    """

    capacity: int = 100
    threshold: float = 0.75
    forget_fraction: float = 0.2
    overflow: str = "replace_lru"

    def __post_init__(self):
        _check_capacity(self.capacity)
        if not isinstance(self.threshold, numbers.Real) or not -1.0 <= self.threshold <= 1.0:
            raise ValueError(
                f"threshold must be a cosine similarity in [-1, 1], got {self.threshold!r}"
            )
        _check_fraction(self.forget_fraction)
        if self.overflow not in OVERFLOW_POLICIES:
            raise ValueError(f"overflow must be one of {OVERFLOW_POLICIES}, got {self.overflow!r}")


def default_config() -> MemoryConfig:
    """The reference settings: 100 slots, threshold 0.75, forget 20 %, LRU replacement."""
    return MemoryConfig()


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


@struct.dataclass
class Localization:
    """What one memory update did (add a leading batch axis B under vmap).

    Fields:
      kind:     () int32, KIND_STAY 0 / KIND_REVISIT 1 / KIND_NEW 2 / KIND_REPLACED 3
                (KIND_START 4 from `step_memory` at an episode start).
      node:     () int32, the node the agent is localised at after the update.
      previous: () int32, the current node before the update.
    """

    kind: jnp.ndarray
    node: jnp.ndarray
    previous: jnp.ndarray


def empty_memory(capacity: int, dim: int) -> GraphMemory:
    """A memory with no nodes: features (capacity, dim) zeros, every mask False, current 0.

    Call `start_episode` (or `step_memory` with episode_start) before localising in it.
    """
    _check_capacity(capacity)
    if not isinstance(dim, numbers.Integral) or isinstance(dim, bool) or dim < 1:
        raise ValueError(f"dim (the embedding size D) must be a positive int, got {dim!r}")
    return GraphMemory(
        features=jnp.zeros((capacity, dim), jnp.float32),
        valid=jnp.zeros((capacity,), bool),
        adjacency=jnp.zeros((capacity, capacity), bool),
        last_visit=jnp.zeros((capacity,), jnp.int32),
        current=jnp.zeros((), jnp.int32),
        forgotten=jnp.zeros((capacity,), bool),
    )


def start_episode(mem: GraphMemory, embedding: jnp.ndarray, t) -> GraphMemory:
    """Clear the map and put node 0 = unit(embedding (D,)) visited at step t (() int); current 0."""
    unit = _checked_unit_embedding(mem, embedding)
    t = _checked_time(t)
    capacity = mem.valid.shape[0]
    first = jnp.arange(capacity) == 0
    return GraphMemory(
        features=jnp.zeros_like(mem.features).at[0].set(unit),
        valid=first,
        adjacency=jnp.zeros_like(mem.adjacency),
        last_visit=jnp.where(first, t, 0).astype(jnp.int32),
        current=jnp.zeros((), jnp.int32),
        forgotten=jnp.zeros_like(mem.forgotten),
    )


def localize(
    mem: GraphMemory, embedding: jnp.ndarray, t, cfg: MemoryConfig | None = None
) -> tuple[GraphMemory, Localization]:
    """Localise the F_loc embedding (D,) observed at step t (() int) in the map.

    With s_i = cos(embedding, node i) and c the current node:
      stay     if s_c > threshold: refresh c's last_visit only (embedding and mask unchanged);
      revisit  else if max over other valid nodes (forgotten ones included) of s_i > threshold:
               move to the argmax (ties → lowest index), overwrite its embedding, refresh its
               time, restore it if forgotten, add the undirected edge c–it;
      new      else add a node in the first free slot with an edge to c;
      replaced else, when all M slots are valid (overflow policy "replace_lru"): reuse the
               non-current node with the smallest last_visit (ties → lowest index): drop all its
               edges, overwrite its embedding and time, clear its forgotten flag, then add the
               edge to c.  The map therefore never exceeds M nodes and c is never replaced.
    On a memory with no valid node it places a node in slot 0 without edges.  cfg (None → the
    defaults) must have cfg.capacity == M.  Returns the new memory and a `Localization`.
    """
    cfg = _checked_config(cfg, mem)
    unit = _checked_unit_embedding(mem, embedding)
    t = _checked_time(t)
    fields, loc = localize_structure(mem, mem.features @ unit, t, cfg)
    moved = loc.kind != KIND_STAY
    features = mem.features.at[loc.node].set(jnp.where(moved, unit, mem.features[loc.node]))
    return mem.replace(features=features, **fields), loc


def localize_structure(mem, similarity: jnp.ndarray, t, cfg: MemoryConfig) -> tuple[dict, Localization]:
    """The structural part of `localize`, given the similarity (M,) of the embedding to each slot.

    mem: anything with GraphMemory's valid, adjacency, last_visit, current, forgotten fields (one
    env).  Returns (the new values of those five fields as a dict, Localization); the slot whose
    content becomes the embedding is `Localization.node` wherever kind != KIND_STAY.  Shared by
    `localize` and the index tables of the replay (`acting.memory_tables`), so both decide alike.
    """
    previous = mem.current
    has_previous = mem.valid[previous]
    stay = has_previous & (similarity[previous] > cfg.threshold)
    others = mem.valid & (jnp.arange(mem.valid.shape[0]) != previous)
    best = jnp.argmax(jnp.where(others, similarity, -jnp.inf))
    revisit = ~stay & others[best] & (similarity[best] > cfg.threshold)
    full = jnp.all(mem.valid)
    cases = [stay, revisit, full]
    kind = jnp.select(cases, [KIND_STAY, KIND_REVISIT, KIND_REPLACED], KIND_NEW).astype(jnp.int32)
    node = jnp.select(cases, [previous, best, _least_recent_other(mem, others)], _first_free(mem))
    node = node.astype(jnp.int32)
    moved = kind != KIND_STAY
    adjacency = _drop_edges(mem.adjacency, node, kind == KIND_REPLACED)
    adjacency = _add_edge(adjacency, node, previous, moved & has_previous)
    fields = dict(
        valid=mem.valid.at[node].set(True),
        adjacency=adjacency,
        last_visit=mem.last_visit.at[node].set(t),
        current=node,
        forgotten=mem.forgotten.at[node].set(mem.forgotten[node] & ~moved),
    )
    return fields, Localization(kind=kind, node=node, previous=previous)


def forget_lowest(mem: GraphMemory, attention: jnp.ndarray, fraction) -> GraphMemory:
    """Mark the ⌊fraction·N⌋ valid nodes with the lowest attention (M,) as forgotten.

    `attention` is the goal decoder's head-averaged attention of this step over the M map slots
    (the LTM token excluded); entries of invalid slots are ignored.  Already-forgotten nodes rank
    lowest (as if their attention were −inf) and stay forgotten, so the forgotten set is sticky
    and has max(previous size, ⌊fraction·N⌋) nodes.  Ties → lower slot first.  fraction 0 is
    a no-op.  `fraction` is a float in [0, 1] (or a () array).
    """
    _check_fraction(fraction)
    attention = jnp.asarray(attention, jnp.float32)
    if attention.shape != mem.valid.shape:
        raise ValueError(
            f"attention must have shape {mem.valid.shape} (one score per map slot, LTM excluded), "
            f"got {attention.shape}"
        )
    budget = jnp.floor(fraction * num_nodes(mem) + _FLOOR_SLACK).astype(jnp.int32)
    group = jnp.where(mem.forgotten, 0, jnp.where(mem.valid, 1, 2))
    order = jnp.lexsort((attention, group))  # stable
    rank = jnp.zeros_like(order).at[order].set(jnp.arange(order.shape[0], dtype=order.dtype))
    return mem.replace(forgotten=mem.forgotten | (mem.valid & (rank < budget)))


def restore_all(mem: GraphMemory) -> GraphMemory:
    """Clear every forgotten flag (e.g. when a sub-goal is reached)."""
    return mem.replace(forgotten=jnp.zeros_like(mem.forgotten))


def step_memory(
    mem: GraphMemory,
    embedding: jnp.ndarray,
    t,
    episode_start,
    goal_changed,
    cfg: MemoryConfig | None = None,
) -> tuple[GraphMemory, Localization]:
    """One per-step memory update for embedding (D,) at step t; flags are () bool (traced is fine).

    episode_start → `start_episode` (Localization kind KIND_START, node 0); otherwise `localize`.
    goal_changed → `restore_all`, applied after localisation.  Both paths are computed and one is
    selected, so the function is branch-free under vmap.  cfg as in `localize`.
    """
    episode_start = _checked_flag("episode_start", episode_start)
    goal_changed = _checked_flag("goal_changed", goal_changed)
    localized, loc = localize(mem, embedding, t, cfg)
    started = start_episode(mem, embedding, t)
    start_loc = Localization(
        kind=jnp.int32(KIND_START), node=jnp.zeros((), jnp.int32), previous=mem.current
    )
    new_mem = _select(episode_start, started, localized)
    new_mem = new_mem.replace(forgotten=new_mem.forgotten & ~goal_changed)
    return new_mem, _select(episode_start, start_loc, loc)


def retained(mem: GraphMemory) -> jnp.ndarray:
    """(M,) bool: slots that hold a node that is not forgotten."""
    return mem.valid & ~mem.forgotten


def retained_adjacency(mem: GraphMemory) -> jnp.ndarray:
    """(M, M) bool: the edges whose both ends are retained nodes."""
    keep = retained(mem)
    return mem.adjacency & keep[:, None] & keep[None, :]


def num_nodes(mem: GraphMemory) -> jnp.ndarray:
    """() int32: number of valid nodes."""
    return jnp.sum(mem.valid, dtype=jnp.int32)


def num_forgotten(mem: GraphMemory) -> jnp.ndarray:
    """() int32: number of forgotten nodes."""
    return jnp.sum(mem.forgotten, dtype=jnp.int32)


def _first_free(mem: GraphMemory) -> jnp.ndarray:
    return jnp.argmax(~mem.valid)


def _least_recent_other(mem: GraphMemory, others: jnp.ndarray) -> jnp.ndarray:
    never = jnp.iinfo(jnp.int32).max
    return jnp.argmin(jnp.where(others, mem.last_visit, never))


def _drop_edges(adjacency: jnp.ndarray, node: jnp.ndarray, when: jnp.ndarray) -> jnp.ndarray:
    keep = ~when
    adjacency = adjacency.at[node, :].set(adjacency[node, :] & keep)
    return adjacency.at[:, node].set(adjacency[:, node] & keep)


def _add_edge(adjacency: jnp.ndarray, a: jnp.ndarray, b: jnp.ndarray, when: jnp.ndarray):
    adjacency = adjacency.at[a, b].set(adjacency[a, b] | when)
    return adjacency.at[b, a].set(adjacency[b, a] | when)


def _select(pred: jnp.ndarray, on_true, on_false):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def _check_capacity(capacity) -> None:
    if not isinstance(capacity, numbers.Integral) or isinstance(capacity, bool) or capacity < 2:
        raise ValueError(
            f"capacity must be an int ≥ 2 (overflow replaces a node other than the current one), "
            f"got {capacity!r}"
        )


def _check_fraction(fraction) -> None:
    if isinstance(fraction, numbers.Real):
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"forget fraction must be in [0, 1], got {fraction!r}")
    elif jnp.ndim(fraction) != 0:
        raise ValueError(f"forget fraction must be a scalar, got shape {jnp.shape(fraction)}")


def _checked_config(cfg, mem: GraphMemory) -> MemoryConfig:
    cfg = default_config() if cfg is None else cfg
    if not isinstance(cfg, MemoryConfig):
        raise ValueError(
            f"cfg must be a MemoryConfig (or None for the defaults), got {type(cfg).__name__}"
        )
    if cfg.capacity != mem.valid.shape[-1]:
        raise ValueError(
            f"the memory has {mem.valid.shape[-1]} slots but cfg.capacity is {cfg.capacity}; "
            "build it with empty_memory(cfg.capacity, dim)"
        )
    return cfg


def _checked_unit_embedding(mem: GraphMemory, embedding) -> jnp.ndarray:
    if mem.features.ndim != 2:
        raise ValueError(
            f"memory features must be (M, D) for one env, got {mem.features.shape}; "
            "use jax.vmap over the batch axis"
        )
    embedding = jnp.asarray(embedding, jnp.float32)
    dim = mem.features.shape[1]
    if embedding.shape != (dim,):
        raise ValueError(
            f"embedding must have shape ({dim},) to match the memory, got {embedding.shape}"
        )
    return embedding / jnp.maximum(jnp.linalg.norm(embedding), 1e-12)


def _checked_time(t) -> jnp.ndarray:
    if jnp.ndim(t) != 0:
        raise ValueError(f"t (the step index) must be a scalar, got shape {jnp.shape(t)}")
    return jnp.asarray(t, jnp.int32)


def _checked_flag(name: str, flag) -> jnp.ndarray:
    if jnp.ndim(flag) != 0:
        raise ValueError(
            f"{name} must be a scalar bool per env (vmap for a batch), got {jnp.shape(flag)}"
        )
    return jnp.asarray(flag, bool)
