"""The graph memory along a stored segment as index tables (ints and bools), without its features.

With a frozen F_loc the memory a replay rebuilds step by step (`memory.step_memory`) depends only on
the stored embeddings and flags.  `build_tables` runs that rebuild once, with no parameters and no
gradient, and keeps per step which embedding each slot holds as an index into the env's
*sources*: concat(start-memory features (M), unit segment embeddings (T)).  The localisation
similarities of every step to every source are one batched matrix product before the scan, so the
scan carries only ints and bools.  `memory_at` turns one step's tables back into the GraphMemory
the step-by-step replay holds (the node features are a gather).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from memonav_jax.agent import memory as graph_memory
from memonav_jax.agent.memory import GraphMemory, MemoryConfig


@struct.dataclass
class MemoryTables:
    """The memory of every step of a segment; leading (T, B) on every field (drop T for one step).

    source:     (T, B, M) int32, index into the env's sources (`segment_sources`) of the
                embedding slot m holds (meaningless where not valid).
    valid, forgotten: (T, B, M) bool.  adjacency: (T, B, M, M) bool.  last_visit: (T, B, M) int32.
    current:    (T, B) int32 the node the agent is localised at.
    step:       (T, B) int32 the time since the episode start of the step's observation.
    """

    source: jnp.ndarray
    valid: jnp.ndarray
    adjacency: jnp.ndarray
    last_visit: jnp.ndarray
    current: jnp.ndarray
    forgotten: jnp.ndarray
    step: jnp.ndarray


def segment_sources(start: GraphMemory, loc: jnp.ndarray) -> jnp.ndarray:
    """(B, M + T, D) float32: start.features (B, M, D) then the unit F_loc embeddings loc (T, B, D)."""
    loc = jnp.asarray(loc, jnp.float32)
    units = loc / jnp.maximum(jnp.linalg.norm(loc, axis=-1, keepdims=True), 1e-12)
    return jnp.concatenate([start.features, jnp.swapaxes(units, 0, 1)], axis=1)


def build_tables(start: GraphMemory, start_step: jnp.ndarray, loc: jnp.ndarray, episode_start: jnp.ndarray,
                 goal_changed: jnp.ndarray, cfg: MemoryConfig) -> MemoryTables:
    """The memory tables of a segment from its start memory.

    start: GraphMemory (B, M, ...) before the segment's first step; start_step (B,) int32 its step
    counter; loc (T, B, D) the stored F_loc embeddings; episode_start, goal_changed (T, B) bool.
    Equal, step for step, to the memories `policy.update_memory` builds (same localisation code,
    `memory.localize_structure`).  No gradient flows through it.
    """
    _check_segment(start, start_step, loc, episode_start, goal_changed, cfg)
    sources = jax.lax.stop_gradient(segment_sources(start, loc))
    units = sources[:, start.valid.shape[1]:]
    similarity = jnp.einsum("bsd,btd->tbs", sources, units, precision=jax.lax.Precision.HIGHEST)
    first = MemoryTables(
        source=jnp.broadcast_to(jnp.arange(start.valid.shape[1], dtype=jnp.int32), start.valid.shape),
        valid=start.valid, adjacency=start.adjacency, last_visit=start.last_visit, current=start.current,
        forgotten=start.forgotten, step=jnp.asarray(start_step, jnp.int32))
    update = jax.vmap(_step_table, in_axes=(0, 0, None, 0, 0, None))

    def body(table, xs):
        t, sim_row, starts, goal = xs
        table = update(table, sim_row, start.valid.shape[1] + t, starts, goal, cfg)
        return table, table

    steps = jnp.arange(loc.shape[0], dtype=jnp.int32)
    _, tables = jax.lax.scan(body, first, (steps, similarity, episode_start.astype(bool), goal_changed.astype(bool)))
    return tables


def _step_table(table: MemoryTables, sim_row: jnp.ndarray, source_index, episode_start, goal_changed,
                cfg: MemoryConfig) -> MemoryTables:
    """One env's `memory.step_memory` on tables: sim_row (M + T,) similarities to the sources."""
    step = jnp.where(episode_start, 0, table.step + 1).astype(jnp.int32)
    fields, loc = graph_memory.localize_structure(table, sim_row[table.source], step, cfg)
    moved = loc.kind != graph_memory.KIND_STAY
    localized = table.replace(source=table.source.at[loc.node].set(
        jnp.where(moved, source_index, table.source[loc.node])), step=step, **fields)
    first = jnp.arange(table.valid.shape[0]) == 0
    started = MemoryTables(
        source=jnp.where(first, source_index, table.source).astype(jnp.int32), valid=first,
        adjacency=jnp.zeros_like(table.adjacency), last_visit=jnp.where(first, step, 0).astype(jnp.int32),
        current=jnp.zeros((), jnp.int32), forgotten=jnp.zeros_like(table.forgotten), step=step)
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(episode_start, a, b), started, localized)
    return new.replace(forgotten=new.forgotten & ~goal_changed)


def memory_at(table: MemoryTables, sources: jnp.ndarray) -> GraphMemory:
    """The GraphMemory (B, M, ...) of one step's tables (B, ...) and the env's sources (B, S, D).

    Invalid slots get zero features, as the memory built step by step has there.
    """
    features = jnp.take_along_axis(sources, table.source[..., None], axis=1)
    return GraphMemory(features=jnp.where(table.valid[..., None], features, 0.0), valid=table.valid,
                       adjacency=table.adjacency, last_visit=table.last_visit, current=table.current,
                       forgotten=table.forgotten)


def _check_segment(start, start_step, loc, episode_start, goal_changed, cfg) -> None:
    batch, capacity = start.valid.shape
    if loc.ndim != 3 or loc.shape[1] != batch or loc.shape[2] != start.features.shape[2]:
        raise ValueError(f"loc must be the (T, B, D) = (T, {batch}, {start.features.shape[2]}) F_loc embeddings "
                         f"of the segment, got {loc.shape}.")
    for name, flag in (("episode_start", episode_start), ("goal_changed", goal_changed)):
        if flag.shape != loc.shape[:2]:
            raise ValueError(f"{name} must be (T, B) = {loc.shape[:2]} flags, got {flag.shape}.")
    if jnp.shape(start_step) != (batch,):
        raise ValueError(f"start_step must be (B,) = ({batch},) step counters, got {jnp.shape(start_step)}.")
    if cfg.capacity != capacity:
        raise ValueError(f"the start memory has {capacity} slots but cfg.capacity is {cfg.capacity}.")
