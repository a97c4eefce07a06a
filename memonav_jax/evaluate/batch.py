"""Jitted batch evaluation: every episode of a pool runs in its own env, all in parallel.

Each env starts on its own episode (`NavEnv.reset_to`), auto-reset is off, and the first `done`
of each env latches that episode's measures; the whole episode loop is one `lax.scan` of
`max_steps` steps.  Datasets larger than `chunk` episodes run chunk by chunk.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from memonav_jax.acting.actor import Actor, RolloutCarry
from memonav_jax.agent import memory as graph_memory
from memonav_jax.agent import policy
from memonav_jax.env.navenv import EnvParams

MEASURES = ("episode/success", "episode/spl", "episode/progress", "episode/ppl", "episode/reference_ppl",
            "episode/goals_reached", "episode/path_length", "episode/steps")


@struct.dataclass
class EpisodeRecord:
    """Per-episode results (leading axis E): the `MEASURES`, plus node counts at the end."""

    measures: dict
    nodes: jnp.ndarray
    forgotten: jnp.ndarray
    done: jnp.ndarray


def episode_keys(key, episode_ids):
    """-> (reset keys (E,), action keys (E,), net key): the randomness of pool episodes `episode_ids`
    (E,), each derived from `key` and the episode's pool index alone."""
    k_reset, k_run, k_net = jax.random.split(key, 3)
    fold = lambda k: jax.vmap(jax.random.fold_in, in_axes=(None, 0))(k, episode_ids)
    return fold(k_reset), fold(k_run), k_net


def step_keys(run_keys, k_net, t):
    """-> (net key, per-episode sample keys (E,)) of step `t` (int32 scalar)."""
    return jax.random.fold_in(k_net, t), jax.vmap(jax.random.fold_in, in_axes=(0, None))(run_keys, t)


def run_episodes(actor: Actor, variables, loc_variables, env_params: EnvParams, episode_ids, key,
                 greedy: bool = False, forgetting: bool | None = None) -> EpisodeRecord:
    """Plays pool episodes `episode_ids` (E,) to the end (or max_steps). Returns `EpisodeRecord` (E).

    Each episode's randomness (actuation noise, sampled actions) comes from `key` folded with its
    pool index, so its result does not depend on which other episodes share its batch (the chunk
    size, the device count); the random_node LTM ablation still draws from one key per step.
    """
    env = actor.env
    num = episode_ids.shape[0]
    reset_keys, run_keys, k_net = episode_keys(key, episode_ids)
    env_state = jax.vmap(env.reset_to, in_axes=(None, 0, 0))(env_params, episode_ids, reset_keys)
    carry = RolloutCarry(env_state, policy.initial_agent_state(actor.cfg, num))
    record = EpisodeRecord(
        measures={k: jnp.zeros(num, env_state.info[k].dtype) for k in MEASURES},
        nodes=jnp.zeros(num, jnp.int32), forgotten=jnp.zeros(num, jnp.int32), done=jnp.zeros(num, bool),
    )

    table = actor.goal_table(variables, env_params, env.config.max_steps, num)

    def body(state, t):
        c, rec = state
        net_key, sample_keys = step_keys(run_keys, k_net, t)
        action, _, _, _, _, agent_state = actor.act(variables, loc_variables, c, net_key, greedy=greedy,
                                                    forgetting=forgetting, goal_table=table, sample_keys=sample_keys)
        nxt = jax.vmap(env.step, in_axes=(None, 0, 0, None))(env_params, c.env_state, action, False)
        first = nxt.done & ~rec.done
        latch = lambda new, old: jnp.where(first, new, old)
        mem = agent_state.memory
        rec = EpisodeRecord(
            measures={k2: latch(nxt.info[k2], rec.measures[k2]) for k2 in MEASURES},
            nodes=latch(jax.vmap(graph_memory.num_nodes)(mem), rec.nodes),
            forgotten=latch(jax.vmap(graph_memory.num_forgotten)(mem), rec.forgotten),
            done=rec.done | nxt.done,
        )
        return (RolloutCarry(nxt, agent_state), rec), None

    (_, record), _ = jax.lax.scan(body, (carry, record), jnp.arange(env.config.max_steps))
    return record


def evaluate_pool(actor: Actor, variables, loc_variables, env_params: EnvParams, key, chunk: int = 1024,
                  greedy: bool = False, forgetting: bool | None = None, progress=None, mesh=None) -> dict:
    """Runs every episode of `env_params.pool`; returns numpy per-episode arrays keyed by measure name.

    Episodes run `chunk` at a time (the last chunk is padded with repeats of its last episode, so
    one compilation serves every chunk).  With a `data` mesh the chunk's envs are sharded over
    its devices (`chunk` is rounded up to a multiple of the device count).  `progress`, if given,
    is called with the number of episodes finished after each chunk.
    """
    import numpy as np

    from memonav_jax import parallel

    total = env_params.num_episodes
    devices = 1 if mesh is None else mesh.size
    chunk = -(-min(chunk, total) // devices) * devices
    if mesh is not None:
        variables, loc_variables, env_params = parallel.replicate((variables, loc_variables, env_params), mesh)
    run = jax.jit(run_episodes, static_argnums=(0,), static_argnames=("greedy", "forgetting"))
    parts = []
    for lo in range(0, total, chunk):
        count = min(chunk, total - lo)
        ids = np.minimum(np.arange(lo, lo + chunk), lo + count - 1).astype(np.int32)
        ids = jnp.asarray(ids) if mesh is None else parallel.shard_envs(ids, mesh)
        rec = run(actor, variables, loc_variables, env_params, ids, key,
                  greedy=greedy, forgetting=forgetting)
        parts.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:count], jax.device_get(rec)))
        if progress is not None:
            progress(count)
    out = {k.split("/")[1]: np.concatenate([p.measures[k] for p in parts]) for k in MEASURES}
    out["nodes"] = np.concatenate([p.nodes for p in parts])
    out["forgotten"] = np.concatenate([p.forgotten for p in parts])
    return out
