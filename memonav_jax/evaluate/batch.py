"""Jitted batch evaluation: every episode of a pool runs in its own env, all in parallel.

Each env starts on its own episode (`NavEnv.reset_to`), auto-reset is off, and the first `done`
of each env latches that episode's measures; the whole episode loop is one `lax.scan` of
`max_steps` steps.  Datasets larger than `chunk` episodes run chunk by chunk.  The metrics come
from `metrics.episode_metrics` of the latched goals, path length and steps; the STOP diagnostics
(`metrics.tally_stops`) and the action counts (`behaviour.tally_actions`) are summed in the scan
carry and summarised by `stop_summary` and `behaviour.action_summary`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from memonav_jax.acting.actor import Actor, RolloutCarry
from memonav_jax.agent import memory as graph_memory
from memonav_jax.agent import policy
from memonav_jax.evaluate import behaviour
from memonav_jax.env import metrics
from memonav_jax.env.navenv import STOP, EnvParams

RESULT_NAMES = {"success": "sr", "spl": "spl", "progress": "pr", "ppl": "ppl", "reference_ppl": "reference_ppl",
                "goals_reached": "goals_reached", "path_length": "path_length", "steps": "steps"}

LATCHED = ("episode/goals_reached", "episode/path_length", "episode/steps")
STOP_FIELDS = ("calls", "hits", "came_within", "stopped_within", "bucket_steps", "bucket_p_stop", "bucket_stops",
               "bucket_closeness")


@struct.dataclass
class EpisodeResult:
    """Per-episode results (leading axis E) of `run_episodes`.

    measures: the `LATCHED` env measures at the episode's first `done` (the metrics are computed from
      them by `metrics.episode_metrics`).  nodes / forgotten: memory node counts at the end.
    stops: `metrics.StopTally` of the episode's steps.  ended_by_stop: (E,) bool, the episode ended
      by a STOP; stop_distance: (E,) geodesic metres to the current goal at that STOP (0 otherwise).
    actions: `behaviour.ActionTally` of the episode's steps.
    """

    measures: dict
    nodes: jnp.ndarray
    forgotten: jnp.ndarray
    done: jnp.ndarray
    stops: metrics.StopTally
    ended_by_stop: jnp.ndarray
    stop_distance: jnp.ndarray
    actions: behaviour.ActionTally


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
                 greedy: bool = False, forgetting: bool | None = None, expert: bool = False,
                 forget_fraction=None) -> EpisodeResult:
    """Plays pool episodes `episode_ids` (E,) to the end (or max_steps). Returns `EpisodeResult` (E).

    With `expert` the in-env shortest-path expert acts instead of the policy (its P(STOP) is 1 where
    it stops, else 0; the memory stays empty): the reference for every measure, with the same
    actuation noise.  forget_fraction: optional (E,) per-episode forgetting fraction p.

    Each episode's randomness (actuation noise, sampled actions) comes from `key` folded with its
    pool index, so its result does not depend on which other episodes share its batch (the chunk
    size, the device count); the random_node LTM ablation still draws from one key per step.
    STOP diagnostics are summed in the scan carry (no per-step storage).
    """
    env = actor.env
    num = episode_ids.shape[0]
    reset_keys, run_keys, k_net = episode_keys(key, episode_ids)
    env_state = jax.vmap(env.reset_to, in_axes=(None, 0, 0))(env_params, episode_ids, reset_keys)
    carry = RolloutCarry(env_state, policy.initial_agent_state(actor.cfg, num))
    zeros = jnp.zeros(num, jnp.int32)
    record = EpisodeResult(
        measures={k: jnp.zeros(num, env_state.info[k].dtype) for k in LATCHED}, nodes=zeros, forgotten=zeros,
        done=jnp.zeros(num, bool), stops=metrics.empty_stop_tally(num), ended_by_stop=jnp.zeros(num, bool),
        stop_distance=jnp.zeros(num, jnp.float32), actions=behaviour.empty_action_tally(num),
    )
    table = None if expert else actor.goal_table(variables, env_params, env.config.max_steps, num, loc_variables)

    def body(state, t):
        c, rec = state
        net_key, sample_keys = step_keys(run_keys, k_net, t)
        if expert:
            action, agent_state = jax.vmap(env.expert_action, in_axes=(None, 0))(env_params, c.env_state), c.agent_state
            stop_prob = (action == STOP).astype(jnp.float32)
            closeness = None  # the expert has no target-distance head
        else:
            action, _, _, _, out, agent_state = actor.act(variables, loc_variables, c, net_key, greedy=greedy,
                                                          forgetting=forgetting, goal_table=table,
                                                          sample_keys=sample_keys, forget_fraction=forget_fraction)
            stop_prob = jax.nn.softmax(out.logits, axis=-1)[:, STOP]
            closeness = jax.nn.sigmoid(out.distance_logit)
        nxt = jax.vmap(env.step, in_axes=(None, 0, 0, None))(env_params, c.env_state, action, False)
        running = ~rec.done
        first = nxt.done & running
        stopped = action == STOP
        distance = c.env_state.episode.distance  # to the current goal, where the action was chosen
        latch = lambda new, old: jnp.where(first, new, old)
        mem = agent_state.memory
        rec = EpisodeResult(
            measures={k2: latch(nxt.info[k2], rec.measures[k2]) for k2 in LATCHED},
            nodes=latch(jax.vmap(graph_memory.num_nodes)(mem), rec.nodes),
            forgotten=latch(jax.vmap(graph_memory.num_forgotten)(mem), rec.forgotten),
            done=rec.done | nxt.done,
            stops=metrics.tally_stops(rec.stops, stop_prob, stopped, distance, env.config.success_distance, running,
                                      closeness),
            ended_by_stop=rec.ended_by_stop | (first & stopped),
            stop_distance=jnp.where(first & stopped, distance, rec.stop_distance),
            actions=behaviour.tally_actions(rec.actions, action, c.agent_state.prev_action,
                                            c.env_state.episode.pose[:, :2], nxt.episode.pose[:, :2],
                                            env.config.motion.forward_m, running),
        )
        return (RolloutCarry(nxt, agent_state.replace(prev_action=action)), rec), None

    (_, record), _ = jax.lax.scan(body, (carry, record), jnp.arange(env.config.max_steps))
    return record


def evaluate_pool(actor: Actor, variables, loc_variables, env_params: EnvParams, key, chunk: int = 1024,
                  greedy: bool = False, forgetting: bool | None = None, progress=None, mesh=None,
                  expert: bool = False) -> dict:
    """Runs every episode of `env_params.pool`; returns numpy per-episode arrays (leading axis P).

    Keys: the `RESULT_NAMES` (metrics of `metrics.episode_metrics`), nodes, forgotten,
    ended_by_stop, stop_distance, "stop_" + each `STOP_FIELDS` of the episode's `StopTally`
    (see `stop_summary`), action_counts (P, 4), blocked_forwards (P,) and turn_reversals (P,)
    (`behaviour.ActionTally`).

    Episodes run `chunk` at a time (the last chunk is padded with repeats of its last episode, so
    one compilation serves every chunk).  With a `data` mesh the chunk's envs are sharded over
    its devices (`chunk` is rounded up to a multiple of the device count).  `progress`, if given,
    is called with the number of episodes finished after each chunk.  `expert`: the in-env
    expert acts instead of the policy (`run_episodes`).
    """
    ids = np.arange(env_params.num_episodes, dtype=np.int32)
    record = play_episodes(actor, variables, loc_variables, env_params, key, ids, None, chunk, greedy, forgetting,
                  progress, mesh, expert)
    return pool_results(env_params, record)


def evaluate_pool_at_fractions(actor: Actor, variables, loc_variables, env_params: EnvParams, key, fractions,
                               chunk: int = 1024, greedy: bool = False, progress=None, mesh=None) -> list[dict]:
    """Runs every pool episode at every forgetting fraction p of `fractions` (F,), all in the same
    batches; returns one `evaluate_pool` result per p.  Each episode has the same randomness at
    every p, and p = 0 forgets nothing (the same as forgetting off).  The policy's agent config
    must have forgetting on."""
    total = env_params.num_episodes
    ids = np.tile(np.arange(total, dtype=np.int32), len(fractions))
    per_env = np.repeat(np.asarray(fractions, np.float32), total)
    record = play_episodes(actor, variables, loc_variables, env_params, key, ids, per_env, chunk, greedy, True,
                  progress, mesh, False)
    take = lambda i: jax.tree_util.tree_map(lambda x: x[i * total:(i + 1) * total], record)
    return [pool_results(env_params, take(i)) for i in range(len(fractions))]


def play_episodes(actor: Actor, variables, loc_variables, env_params: EnvParams, key, episode_ids, fractions,
                  chunk: int, greedy: bool, forgetting: bool | None, progress, mesh, expert: bool) -> EpisodeResult:
    """`run_episodes` over pool episodes `episode_ids` (N,) numpy int32, `chunk` at a time, at the
    per-episode forgetting fractions `fractions` (N,) (None: the config's); returns the numpy
    `EpisodeResult` (N)."""
    from memonav_jax import parallel

    total = len(episode_ids)
    devices = 1 if mesh is None else mesh.size
    chunk = -(-min(chunk, total) // devices) * devices
    if mesh is not None:
        variables, loc_variables, env_params = parallel.replicate((variables, loc_variables, env_params), mesh)
    run = jax.jit(run_episodes, static_argnums=(0,), static_argnames=("greedy", "forgetting", "expert"))
    put = (lambda x: jnp.asarray(x)) if mesh is None else (lambda x: parallel.shard_envs(x, mesh))
    parts = []
    for lo in range(0, total, chunk):
        count = min(chunk, total - lo)
        rows = np.minimum(np.arange(lo, lo + chunk), lo + count - 1)
        fraction = None if fractions is None else put(fractions[rows])
        rec = run(actor, variables, loc_variables, env_params, put(episode_ids[rows]), key,
                  greedy=greedy, forgetting=forgetting, expert=expert, forget_fraction=fraction)
        parts.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:count], jax.device_get(rec)))
        if progress is not None:
            progress(count)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)


def pool_results(env_params: EnvParams, record: EpisodeResult) -> dict:
    """The `evaluate_pool` dict of a numpy `EpisodeResult` (P) of every pool episode in order."""
    pool = jax.device_get(env_params.pool)
    batch = metrics.EpisodeBatch(
        num_goals=np.asarray(pool.num_goals), goals_reached=record.measures["episode/goals_reached"],
        path_length=record.measures["episode/path_length"].astype(np.float64),
        leg_lengths=np.asarray(pool.leg_geodesic, np.float64), steps=record.measures["episode/steps"])
    scores = metrics.episode_metrics(batch)
    out = {name: scores[key] for name, key in RESULT_NAMES.items()}
    out.update(nodes=record.nodes, forgotten=record.forgotten, ended_by_stop=record.ended_by_stop,
               stop_distance=record.stop_distance)
    out.update({f"stop_{name}": getattr(record.stops, name) for name in STOP_FIELDS})
    out.update(action_counts=record.actions.counts, blocked_forwards=record.actions.blocked,
               turn_reversals=record.actions.reversals)
    return out


def stop_summary(results: dict) -> dict:
    """The evaluation's STOP diagnostics from `evaluate_pool` results: `metrics.stop_summary` over
    every episode (stop distances of the episodes that ended by STOP), as JSON numbers; a ratio
    whose count is 0 is None."""
    tally = metrics.StopTally(**{name: results[f"stop_{name}"] for name in STOP_FIELDS})
    summary = metrics.stop_summary(tally, results["stop_distance"], results["ended_by_stop"])
    counts = {"stop/precision": "stop/calls", "stop/recall": "stop/near", "stop/distance_mean": "stop/stops",
              **{f"stop/distance_p{q}": "stop/stops" for q in metrics.STOP_PERCENTILES}}
    for bucket in metrics.DISTANCE_BUCKETS:
        for kind in ("p_stop", "freq", "closeness"):
            counts[f"stop/{kind}_{bucket}"] = f"stop/steps_{bucket}"
    return {key: (None if key in counts and int(summary[counts[key]]) == 0
                  else int(value) if key in counts.values() else float(value))
            for key, value in summary.items()}
