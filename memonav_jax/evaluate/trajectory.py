"""Records what an agent did in a few evaluation episodes, step by step, for pictures and analysis.

`record_episodes` plays pool episodes like `evaluation.run_episodes` (each env on its own episode,
auto-reset off, one jitted `lax.scan` over `max_steps`) and keeps, per step and env, the pose,
the goal index, the action, a done latch, the graph memory's masks and edges, the goal attention,
the LTM output and where each map node lies.  The memory stores no positions: the recorder
tracks them (`track_node_positions`), putting a node at the agent's position whenever the agent
is localised to it by a move (new node, revisit that overwrites it, LRU replacement) or at an
episode start; staying at the current node does not move it.

Step t of a record is the agent's decision at the t-th observation of the episode: `pose[t]` is
where it was observed, the memory fields are the map after that step's update (localisation,
then forgetting by that step's goal attention, which the next step honours), `action[t]` is what
it did, and `done[t]` is True once an action at step ≤ t has ended the episode.  Steps after the
end are kept (the env goes on without auto-reset) but mean nothing; use `episode_length`.

Memory per step is O(E·M²) for the adjacency: keep E small (a few envs) for ≤ 500 steps.
"""

from __future__ import annotations

import dataclasses
import numbers

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from memonav_jax.acting.actor import Actor, RolloutCarry
from memonav_jax.agent import policy
from memonav_jax.agent.memory import GraphMemory
from memonav_jax.env.navenv import STOP, EnvParams, NavEnv
from memonav_jax.evaluate.batch import episode_keys, step_keys

END_MEASURES = ("episode/success", "episode/spl", "episode/progress", "episode/ppl",
                "episode/goals_reached", "episode/path_length", "episode/steps")


@struct.dataclass
class StepTrace:
    """One step of every env (a scan stacks them to leading axes (T, E)).

    pose (E, 3) f32 [x, y, yaw]; goal_index, action, current (E,) int32; done (E,) bool latch;
    valid, forgotten (E, M) bool; adjacency (E, M, M) bool; goal_attention (E, M) f32;
    ltm (E, D) f32 the LTM (global node) output; node_xy (E, M, 2) f32, NaN on empty slots;
    goal_distance (E,) f32 the geodesic distance to the current goal where the action is chosen;
    stop_prob (E,) f32 the policy's probability of STOP; closeness (E,) f32 the target-distance
    head's estimate, sigmoid(distance_logit), of its label max(1 − goal_distance / 2, 0).
    """

    pose: jnp.ndarray
    goal_index: jnp.ndarray
    action: jnp.ndarray
    done: jnp.ndarray
    valid: jnp.ndarray
    adjacency: jnp.ndarray
    current: jnp.ndarray
    forgotten: jnp.ndarray
    goal_attention: jnp.ndarray
    ltm: jnp.ndarray
    node_xy: jnp.ndarray
    goal_distance: jnp.ndarray
    stop_prob: jnp.ndarray
    closeness: jnp.ndarray


@struct.dataclass
class EpisodeEnd:
    """What is latched when each env's episode ends: done (E,) bool, final_pose (E, 3) the pose
    after the last action, measures {name in END_MEASURES: (E,)}."""

    done: jnp.ndarray
    final_pose: jnp.ndarray
    measures: dict


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Host (numpy) record of E episodes over T = max_steps steps; per-step arrays are (T, E, ...).

    Per step: pose (T, E, 3), goal_index (T, E), action (T, E), done (T, E) bool latch,
    valid / forgotten (T, E, M) bool, adjacency (T, E, M, M) bool, current (T, E),
    goal_attention (T, E, M), ltm (T, E, D), node_xy (T, E, M, 2) (NaN on empty slots),
    goal_distance / stop_prob / closeness (T, E) (`StepTrace`).
    Per env: episode_ids (E,) pool indices, scene_index (E,), num_goals (E,), start (E, 3),
    goals (E, K, 3), final_pose (E, 3), measures {name: (E,)} ('episode/...' of `END_MEASURES`).
    """

    pose: np.ndarray
    goal_index: np.ndarray
    action: np.ndarray
    done: np.ndarray
    valid: np.ndarray
    adjacency: np.ndarray
    current: np.ndarray
    forgotten: np.ndarray
    goal_attention: np.ndarray
    ltm: np.ndarray
    node_xy: np.ndarray
    goal_distance: np.ndarray
    stop_prob: np.ndarray
    closeness: np.ndarray
    episode_ids: np.ndarray
    scene_index: np.ndarray
    num_goals: np.ndarray
    start: np.ndarray
    goals: np.ndarray
    final_pose: np.ndarray
    measures: dict

    @property
    def num_steps(self) -> int:
        return int(self.pose.shape[0])

    @property
    def num_envs(self) -> int:
        return int(self.pose.shape[1])

    def _check_env(self, i: int) -> int:
        if not isinstance(i, numbers.Integral) or not 0 <= i < self.num_envs:
            raise ValueError(f"env index must be an int in [0, {self.num_envs}), got {i!r}")
        return int(i)

    def episode_length(self, i: int) -> int:
        """Actions taken in env i's episode (the step of its first done + 1; T if it never ended)."""
        i = self._check_env(i)
        ended = np.flatnonzero(self.done[:, i])
        return int(ended[0]) + 1 if ended.size else self.num_steps

    def path(self, i: int) -> np.ndarray:
        """(L + 1, 2) positions walked by env i: one per observation, then the final pose."""
        i = self._check_env(i)
        length = self.episode_length(i)
        return np.concatenate([self.pose[:length, i, :2], self.final_pose[None, i, :2]])

    def goal_switches(self, i: int) -> np.ndarray:
        """(S,) steps t of env i's episode whose goal differs from step t−1's (a goal was reached)."""
        i = self._check_env(i)
        goal = self.goal_index[: self.episode_length(i), i]
        return np.flatnonzero(goal[1:] != goal[:-1]) + 1

    def stop_trace(self, i: int) -> dict[str, np.ndarray]:
        """Env i's STOP signals over its L steps, (L,) each: goal_distance (m), stop_prob,
        closeness (the head's estimate) and its label max(1 − goal_distance / 2, 0)."""
        i = self._check_env(i)
        length = self.episode_length(i)
        distance = self.goal_distance[:length, i]
        return {"goal_distance": distance, "stop_prob": self.stop_prob[:length, i],
                "closeness": self.closeness[:length, i], "closeness_label": np.maximum(1.0 - distance / 2.0, 0.0)}

    def ltm_change(self, i: int) -> np.ndarray:
        """(L − 1,) L2 norm of the LTM output's change from step t−1 to t, t = 1 .. L−1, in env i."""
        i = self._check_env(i)
        ltm = self.ltm[: self.episode_length(i), i]
        return np.linalg.norm(np.diff(ltm, axis=0), axis=-1)


# ----------------------------------------------------------------------------- device side


def track_node_positions(positions, before: GraphMemory, after: GraphMemory, xy, episode_start) -> jnp.ndarray:
    """Node positions after one memory update of a batch of E envs.

    positions: (E, M, 2) before the update.  before / after: the batched GraphMemory (E, M, ...)
    around the update.  xy: (E, 2) where the observation was taken.  episode_start: (E,) bool.
    The node the agent is localised at is (re)placed at xy when the current node changed or the
    episode started; slots that are not valid after the update become NaN.  Returns (E, M, 2).
    """
    slots = jnp.arange(after.valid.shape[-1])
    moved = (after.current != before.current) | episode_start
    written = moved[:, None] & (slots[None, :] == after.current[:, None])
    positions = jnp.where(written[..., None], xy[:, None, :], positions)
    return jnp.where(after.valid[..., None], positions, jnp.nan)


def _latch_end(end: EpisodeEnd, done, pose, info) -> EpisodeEnd:
    first = done & ~end.done
    return EpisodeEnd(
        done=end.done | done,
        final_pose=jnp.where(first[:, None], pose, end.final_pose),
        measures={k: jnp.where(first, info[k], end.measures[k]) for k in END_MEASURES},
    )


def _trace(state, action, out: policy.PolicyOutput, agent_state: policy.AgentState, done, node_xy) -> StepTrace:
    mem = agent_state.memory
    return StepTrace(
        pose=state.episode.pose, goal_index=state.episode.goal_index, action=action, done=done,
        valid=mem.valid, adjacency=mem.adjacency, current=mem.current, forgotten=mem.forgotten,
        goal_attention=out.goal_attention, ltm=out.ltm_out, node_xy=node_xy,
        goal_distance=state.info["distance"], stop_prob=jax.nn.softmax(out.logits, axis=-1)[:, STOP],
        closeness=jax.nn.sigmoid(out.distance_logit),
    )


def _record_device(actor: Actor, variables, loc_variables, env_params: EnvParams, episode_ids, key,
                   greedy: bool, forgetting: bool | None):
    """The jitted scan: -> (StepTrace (T, E, ...), EpisodeEnd (E, ...))."""
    env = actor.env
    num = episode_ids.shape[0]
    reset_keys, run_keys, k_net = episode_keys(key, episode_ids)
    env_state = jax.vmap(env.reset_to, in_axes=(None, 0, 0))(env_params, episode_ids, reset_keys)
    carry = RolloutCarry(env_state, policy.initial_agent_state(actor.cfg, num))
    slots = carry.agent_state.memory.valid.shape[-1]
    positions = jnp.full((num, slots, 2), jnp.nan, jnp.float32)
    end = EpisodeEnd(done=jnp.zeros(num, bool), final_pose=env_state.episode.pose,
                     measures={k: jnp.zeros(num, env_state.info[k].dtype) for k in END_MEASURES})
    step_env = jax.vmap(env.step, in_axes=(None, 0, 0, None))
    table = actor.goal_table(variables, env_params, env.config.max_steps, num, loc_variables)

    def body(loop, t):
        c, positions, end = loop
        state = c.env_state
        net_key, sample_keys = step_keys(run_keys, k_net, t)
        action, _, _, _, out, agent_state = actor.act(variables, loc_variables, c, net_key, greedy=greedy,
                                                      forgetting=forgetting, goal_table=table,
                                                      sample_keys=sample_keys)
        positions = track_node_positions(positions, c.agent_state.memory, agent_state.memory,
                                         state.episode.pose[:, :2], state.info["episode_start"])
        nxt = step_env(env_params, state, action, False)
        end = _latch_end(end, nxt.done, nxt.episode.pose, nxt.info)
        trace = _trace(state, action, out, agent_state, end.done, positions)
        return (RolloutCarry(nxt, agent_state), positions, end), trace

    (last, _, end), traces = jax.lax.scan(body, (carry, positions, end), jnp.arange(env.config.max_steps))
    final_pose = jnp.where(end.done[:, None], end.final_pose, last.env_state.episode.pose)
    return traces, end.replace(final_pose=final_pose)


_record_jit = jax.jit(_record_device, static_argnums=(0,), static_argnames=("greedy", "forgetting"))


# ----------------------------------------------------------------------------- public API


def _checked_ids(episode_ids, num_episodes: int) -> jnp.ndarray:
    ids = np.asarray(episode_ids)
    if ids.ndim != 1 or ids.size == 0 or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"episode_ids must be a non-empty 1-D array of int pool indices, got shape "
                         f"{ids.shape} and dtype {ids.dtype}")
    bad = ids[(ids < 0) | (ids >= num_episodes)]
    if bad.size:
        raise ValueError(f"episode ids {bad.tolist()} are outside the pool of {num_episodes} episodes "
                         f"(valid: 0 .. {num_episodes - 1})")
    return jnp.asarray(ids, jnp.int32)


def _check_flags(greedy, forgetting) -> None:
    if not isinstance(greedy, bool):
        raise ValueError(f"greedy must be a Python bool, got {greedy!r}")
    if forgetting is not None and not isinstance(forgetting, bool):
        raise ValueError(f"forgetting must be None (the config's setting) or a Python bool, got {forgetting!r}")


def record_episodes(actor: Actor, variables, loc_variables, env_params: EnvParams, episode_ids, key,
                    greedy: bool = False, forgetting: bool | None = None) -> Trajectory:
    """Plays pool episodes `episode_ids` (E,) for max_steps steps and records every step.

    variables / loc_variables: the policy's and F_loc's variables.  key: PRNG key (the same key
    and ids give the same record).  greedy: argmax actions instead of sampling.  forgetting:
    None → the config's evaluation setting.  Returns a host `Trajectory` (T = max_steps).
    """
    _check_flags(greedy, forgetting)
    ids = _checked_ids(episode_ids, env_params.num_episodes)
    traces, end = jax.device_get(_record_jit(actor, variables, loc_variables, env_params, ids, key,
                                             greedy=greedy, forgetting=forgetting))
    pool = jax.device_get(env_params.pool)
    host_ids = np.asarray(ids)
    per_step = {f.name: np.asarray(getattr(traces, f.name)) for f in dataclasses.fields(StepTrace)}
    return Trajectory(
        **per_step, episode_ids=host_ids, scene_index=np.asarray(pool.scene_index)[host_ids],
        num_goals=np.asarray(pool.num_goals)[host_ids], start=np.asarray(pool.start)[host_ids],
        goals=np.asarray(pool.goals)[host_ids], final_pose=np.asarray(end.final_pose),
        measures={k: np.asarray(v) for k, v in end.measures.items()},
    )


def _views_device(env: NavEnv, env_params: EnvParams, episode, goal_index, poses, steps):
    obs = jax.vmap(env.observation_at, in_axes=(None, None, 0, 0, 0))(env_params, episode, goal_index, poses, steps)
    return obs["rgb"], obs["goal_rgb"]


_views_jit = jax.jit(_views_device, static_argnums=(0,))


def views_at(env: NavEnv, env_params: EnvParams, traj: Trajectory, i: int, steps) -> tuple[np.ndarray, np.ndarray]:
    """The current and goal RGB panoramas of env i at `steps` (S,) of its record, re-rendered.

    Returns (rgb (S, H, W, 3) uint8, goal_rgb (S, H, W, 3) uint8).  Steps must lie in
    [0, episode_length(i)).
    """
    i = traj._check_env(i)
    steps = np.asarray(steps, np.int64).reshape(-1)
    length = traj.episode_length(i)
    if steps.size == 0 or np.any((steps < 0) | (steps >= length)):
        raise ValueError(f"steps must be a non-empty list in [0, {length}) (env {i}'s episode length), got "
                         f"{steps.tolist()}")
    padded = np.resize(steps, 1 << (steps.size - 1).bit_length())  # few distinct shapes → few compiles
    rgb, goal_rgb = _views_jit(env, env_params, jnp.int32(traj.episode_ids[i]),
                               jnp.asarray(traj.goal_index[padded, i]), jnp.asarray(traj.pose[padded, i]),
                               jnp.asarray(padded, jnp.int32))
    return np.asarray(rgb)[: steps.size], np.asarray(goal_rgb)[: steps.size]
