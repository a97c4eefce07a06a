"""Rollouts over vmapped envs, and the replay that recomputes the agent along a stored segment.

A segment stores, per step, only what replays it (DESIGN.md "PPO storage"): the pose and episode
indices (the panorama is re-rendered from them), the frozen F_loc embedding (the memory is rebuilt
from it), the flags and the PPO quantities — never a 100×512 memory per step.  The agent state at
the segment start is kept once.  With agent.goal_match the goal's F_loc embedding (obs.goal_loc)
is not stored either: it comes from a table of every pool goal's F_loc embedding
(`Actor.pool_goal_locs`, where embedding the P·K pool goals once is cheaper than each step's goal),
or else F_loc embeds the goal panorama beside the current one, at each decision of a rollout and
over the re-rendered observations of a replay (F_loc is frozen, so all give the same per-step value).

The env's observation dict becomes the agent's typed observation here (`Actor.observation`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from memonav_jax import parallel
from memonav_jax.acting import goal_cache
from memonav_jax.acting import replay as replay_lib
from memonav_jax.agent import policy
from memonav_jax.agent.agent import Agent
from memonav_jax.agent.agent_config import AgentConfig
from memonav_jax.agent.encoders import RunningMeanAndVar, encoder_input
from memonav_jax.agent.observation import EmbeddedObservation, ImageObservation, Panorama
from memonav_jax.env.navenv import EnvParams, NavEnv, NavState

GOAL_SLOTS_PER_ENV = 4  # distinct goals per env a replayed segment encodes in one batch (goal_cache)
PANORAMAS_PER_BATCH = 2048  # encoders over a stored segment run on about this many panoramas at once


@struct.dataclass
class StepRecord:
    """One step of a segment; a stored segment has leading axes (T, B) on every field.

    episode, goal_index, step: int32; pose: (3,) f32; loc: (D,) f32 F_loc embedding;
    episode_start, goal_changed, done: bool; action: int32; log_prob, value, reward: f32;
    have_been, target_score: f32 auxiliary labels of the observation.
    """

    episode: jnp.ndarray
    goal_index: jnp.ndarray
    step: jnp.ndarray
    pose: jnp.ndarray
    loc: jnp.ndarray
    episode_start: jnp.ndarray
    goal_changed: jnp.ndarray
    action: jnp.ndarray
    log_prob: jnp.ndarray
    value: jnp.ndarray
    reward: jnp.ndarray
    done: jnp.ndarray
    have_been: jnp.ndarray
    target_score: jnp.ndarray


@struct.dataclass
class RolloutCarry:
    """What a rollout carries from one step (and one update) to the next; leading axis B."""

    env_state: NavState
    agent_state: policy.AgentState


@struct.dataclass
class EpisodeStats:
    """Sums over the episodes that ended in a segment (scalars)."""

    count: jnp.ndarray
    success: jnp.ndarray
    spl: jnp.ndarray
    progress: jnp.ndarray
    steps: jnp.ndarray

    @staticmethod
    def of(state: NavState) -> EpisodeStats:
        done = state.done.astype(jnp.float32)
        info = state.info
        return EpisodeStats(
            count=done.sum(), success=(done * info["episode/success"]).sum(), spl=(done * info["episode/spl"]).sum(),
            progress=(done * info["episode/progress"]).sum(), steps=(done * info["episode/steps"]).sum(),
        )


class Actor:
    """Static glue between the env and the agent: localisation, acting, expert steps, replay."""

    def __init__(self, env: NavEnv, agent_config: AgentConfig, mesh=None):
        self.env = env
        self.cfg = agent_config
        self.mesh = mesh  # a `data` mesh: env-batched arrays made inside jit are pinned to it
        self.agent = Agent(agent_config)
        self.loc_net = self.agent.loc_net

    @staticmethod
    def observation(state: NavState) -> ImageObservation:
        """The agent's observation of the env observations state.obs (B envs)."""
        return ImageObservation.from_dict(state.obs)

    def localise(self, loc_variables, panorama: Panorama) -> jnp.ndarray:
        """(B, D) F_loc embeddings of a batch of panoramas (frozen: no gradient)."""
        return self.agent.localise({"loc": loc_variables}, panorama)

    def shard(self, tree):
        """Pins env-batched arrays to the mesh's `data` axis (identity without a mesh)."""
        return parallel.constrain_envs(tree, self.mesh)

    def reset(self, env_params: EnvParams, key, num_envs: int) -> NavState:
        """`num_envs` fresh envs on random pool episodes."""
        return self.shard(jax.vmap(self.env.reset, in_axes=(None, 0))(env_params, jax.random.split(key, num_envs)))

    def initial_carry(self, env_params: EnvParams, key, num_envs: int) -> RolloutCarry:
        agent_state = self.shard(policy.initial_agent_state(self.cfg, num_envs))
        return RolloutCarry(env_state=self.reset(env_params, key, num_envs), agent_state=agent_state)

    def env_step(self, env_params: EnvParams, env_state: NavState, action, render: bool = True) -> NavState:
        """The batch's `NavEnv.step`; render=False leaves obs {} (nothing rendered)."""
        step = functools.partial(self.env.step, render=render)
        return jax.vmap(step, in_axes=(None, 0, 0))(env_params, env_state, action)

    def observe(self, env_params: EnvParams, env_state: NavState) -> NavState:
        """`env_state` with the observations of its episode states rendered (B panoramas)."""
        return env_state.replace(obs=jax.vmap(self.env.observe, in_axes=(None, 0))(env_params, env_state.episode))

    def record(self, state: NavState, loc, action, log_prob, value, next_state: NavState) -> StepRecord:
        ep, info = state.episode, state.info
        return StepRecord(
            episode=ep.episode, goal_index=ep.goal_index, step=ep.step, pose=ep.pose, loc=loc,
            episode_start=info["episode_start"], goal_changed=info["goal_changed"], action=action,
            log_prob=log_prob, value=value, reward=next_state.reward, done=next_state.done,
            have_been=info["have_been"], target_score=info["target_distance_score"],
        )

    def goal_table(self, variables, env_params: EnvParams, steps: int, batch: int,
                   loc_variables=None) -> goal_cache.GoalTable | None:
        """Every pool goal's F_vis embedding (P, K, D) for `steps` × `batch` decisions with fixed
        variables, and with agent.goal_match and `loc_variables` its F_loc embedding, as a
        `goal_cache.GoalTable`; None when encoding each decision's goal is cheaper (P·K > steps·batch)."""
        if not goal_cache.table_pays(env_params.goal_rgb, steps, batch):
            return None
        encode = functools.partial(policy.encode_panoramas, variables, self.cfg)
        embedding = goal_cache.pool_goal_embeddings(encode, env_params.goal_rgb, env_params.goal_depth)
        return goal_cache.GoalTable(embedding=embedding,
                                    loc=self.pool_goal_locs(loc_variables, env_params, steps, batch))

    def pool_goal_locs(self, loc_variables, env_params: EnvParams, steps: int, batch: int):
        """(P, K, D) F_loc embeddings of every pool goal where agent.goal_match reads them and
        `goal_cache.table_pays`; else None.  F_loc is frozen, so the table serves rollouts and
        replays alike."""
        if not self.cfg.goal_match or loc_variables is None or not goal_cache.table_pays(
                env_params.goal_rgb, steps, batch):
            return None
        localise = lambda rgb, depth: self.localise(loc_variables, Panorama(rgb=rgb, depth=depth))
        return goal_cache.pool_goal_embeddings(localise, env_params.goal_rgb, env_params.goal_depth)

    def act(self, variables, loc_variables, carry: RolloutCarry, key, greedy: bool = False, forgetting=None,
            goal_table=None, sample_keys=None, forget_fraction=None):
        """One agent decision for the batch: returns (action, log_prob, value, loc, output, agent_state).

        goal_table: optional `goal_cache.GoalTable` (`goal_table`) whose pool goal embeddings are
        used instead of F_vis (and, with agent.goal_match, F_loc) on the goal panoramas.  sample_keys: optional (B,) keys, one per env, to sample each env's
        action with its own key (so an env's actions do not depend on its batch position).
        forget_fraction: optional (B,) per-env forgetting fraction p (`policy.agent_step`).
        With agent.goal_match and no F_loc table, F_loc embeds the goal panoramas beside the current ones."""
        state = carry.env_state
        k_net, k_sample = jax.random.split(key)
        obs = self.observation(state)
        goal_at = (state.episode.episode, state.episode.goal_index)
        loc_table = None if goal_table is None else goal_table.loc
        if self.cfg.goal_match and loc_table is None:
            loc, goal_loc = self.localise_with_goal(loc_variables, obs)
            obs = obs.replace(goal_loc=goal_loc)
        else:
            loc = self.localise(loc_variables, obs.current)
            obs = obs if loc_table is None else obs.replace(goal_loc=loc_table[goal_at])
        if goal_table is not None:
            obs = obs.with_goal_embedding(goal_table.embedding[goal_at])
        out, agent_state = self.agent.step({"policy": variables, "loc": loc_variables}, carry.agent_state, obs,
                                           state.info["episode_start"], state.info["goal_changed"], k_net,
                                           train=False, forgetting=forgetting, loc=loc,
                                           forget_fraction=forget_fraction)
        if sample_keys is None:
            sampled = jax.random.categorical(k_sample, out.logits)
        else:
            sampled = jax.vmap(jax.random.categorical)(sample_keys, out.logits)
        action = jnp.where(greedy, jnp.argmax(out.logits, axis=-1), sampled).astype(jnp.int32)
        log_prob = jnp.take_along_axis(jax.nn.log_softmax(out.logits), action[:, None], axis=-1)[:, 0]
        return action, log_prob, out.value, loc, out, agent_state.replace(prev_action=action)

    def localise_with_goal(self, loc_variables, obs: ImageObservation):
        """(loc (B, D), goal_loc (B, D)): F_loc of the current and the goal panoramas, in one batch."""
        both = Panorama(rgb=jnp.concatenate([obs.current.rgb, obs.goal.rgb]),
                        depth=jnp.concatenate([obs.current.depth, obs.goal.depth]))
        loc = self.localise(loc_variables, both)
        return loc[:obs.current.rgb.shape[0]], loc[obs.current.rgb.shape[0]:]

    def policy_segment(self, variables, loc_variables, env_params, carry: RolloutCarry, key, length: int):
        """`length` policy steps. Returns (carry, records (T, B), stats, last_value (B,)).

        The policy acts as the training replay of these records runs it: forgetting only with
        agent.train_forgetting (the paper's forgetting module acts at test time only), so the
        recorded log-probabilities are those of the policy PPO trains."""
        batch = carry.env_state.done.shape[0]
        table = self.goal_table(variables, env_params, length + 1, batch, loc_variables)

        forgetting = self.cfg.forgetting_active(train=True)

        def body(c, k):
            action, log_prob, value, loc, _, agent_state = self.act(variables, loc_variables, c, k, goal_table=table,
                                                                    forgetting=forgetting)
            next_state = self.env_step(env_params, c.env_state, action)
            rec = self.record(c.env_state, loc, action, log_prob, value, next_state)
            return RolloutCarry(next_state, agent_state), (rec, EpisodeStats.of(next_state))

        keys = jax.random.split(key, length + 1)
        carry, (records, stats) = jax.lax.scan(body, carry, keys[:-1])
        _, _, last_value, _, _, _ = self.act(variables, loc_variables, carry, keys[-1], goal_table=table,
                                             forgetting=forgetting)
        return carry, records, sum_stats(stats), last_value

    def expert_segment(self, loc_variables, env_params, env_state: NavState, length: int):
        """`length` shortest-path-expert steps from `env_state`. Returns (state, records, stats).

        The expert needs no network, so its scan renders nothing (`expert_steps`); F_loc then
        embeds the segment's observations, each rendered once, in large batches (`over_segment`),
        and the returned state's observations are rendered once at the end.
        """
        state, records, stats = self.expert_steps(env_params, env_state, length)
        loc = self.over_segment(env_params, records, lambda obs: self.localise(loc_variables, obs.current))
        return self.observe(env_params, state), records.replace(loc=loc), stats

    def expert_steps(self, env_params, env_state: NavState, length: int):
        """The expert's scan without rendering: -> (state with obs {}, records (loc zeros), stats)."""
        expert = jax.vmap(self.env.expert_action, in_axes=(None, 0))
        no_loc = jnp.zeros(env_state.done.shape + (self.cfg.embed_dim,), jnp.float32)

        def body(state, _):
            action = expert(env_params, state)
            next_state = self.env_step(env_params, state, action, render=False)
            zeros = jnp.zeros(action.shape, jnp.float32)
            rec = self.record(state, no_loc, action, zeros, zeros, next_state)
            return next_state, (rec, EpisodeStats.of(next_state))

        state, (records, stats) = jax.lax.scan(body, env_state.replace(obs={}), None, length=length)
        return state, records, sum_stats(stats)

    def over_segment(self, env_params, records: StepRecord, fn, remat: bool = False):
        """fn(ImageObservation of B envs) -> (B, ...) applied to every step of a stored segment (T, B),
        its observations re-rendered from the stored poses, ≈ PANORAMAS_PER_BATCH panoramas per call.
        remat: recompute each batch in the backward pass instead of storing its activations."""
        observe = jax.vmap(self.env.observation_at, in_axes=(None, 0, 0, 0, 0))
        render = lambda rec: ImageObservation.from_dict(observe(env_params, rec.episode, rec.goal_index, rec.pose,
                                                                rec.step))
        one_step = lambda rec: fn(render(rec))
        steps, batch = records.action.shape
        return jax.lax.map(jax.checkpoint(one_step) if remat else one_step, records,
                           batch_size=replay_lib.chunk_steps(steps, batch, PANORAMAS_PER_BATCH))

    def updated_input_stats(self, batch_stats: dict, obs: ImageObservation) -> dict:
        """F_vis's running input statistics merged with a batch of observations (current + goal).

        Once per update, on the segment's first observations: the reference updates them on every
        training forward pass; once per update over B·2 panoramas gives the same estimate cheaply.
        """
        stats = batch_stats["visual_encoder"]["input_norm"]
        x = jnp.concatenate([encoder_input(obs.current.rgb, obs.current.depth),
                             encoder_input(obs.goal.rgb, obs.goal.depth)])
        _, new = RunningMeanAndVar().apply({"batch_stats": stats}, x, True, mutable=["batch_stats"])
        encoder_stats = {**batch_stats["visual_encoder"], "input_norm": new["batch_stats"]}
        return {**batch_stats, "visual_encoder": encoder_stats}

    def replay(self, variables, env_params, start: policy.AgentState, records: StepRecord, key,
               train: bool = True, remat: bool = True, loc_variables=None, train_vis: bool = True, drop_prev=None):
        """Recomputes the agent's outputs along a stored segment (T, B) from its start state.

        F_vis runs outside the recurrence: over the observations re-rendered from the stored poses
        in large batches (`over_segment`), and once per distinct goal of the segment
        (`goal_cache.segment_goal_embeddings`); the memory is rebuilt from the stored F_loc
        embeddings; previous actions come from the records. Returns PolicyOutput (T, B, ...).
        Where `replay.replay_mode(cfg, train)` is "parallel" the branch before the LSTM runs over
        all steps at once (`replay.parallel_replay`); else one `lax.scan` of the agent step.
        loc_variables: F_loc's variables, needed with agent.goal_match (the goals' F_loc embeddings).
        train_vis: False stops the gradient at F_vis's embeddings (a frozen F_vis: no backward pass
        through it is compiled).  drop_prev: None or (T, B) bool, steps whose previous action the
        policy does not see (`replay.hide_previous_actions`).
        """
        encode = functools.partial(policy.encode_panoramas, variables, self.cfg)
        if not train_vis:
            encode = lambda rgb, depth, encode=encode: jax.lax.stop_gradient(encode(rgb, depth))
        goal_locs = self.pool_goal_locs(loc_variables, env_params, *records.action.shape)
        frame = self.replay_frame(encode, loc_variables, embed_goals=goal_locs is None)
        frames, goal_loc = self.over_segment(env_params, records, frame, remat=remat)
        if goal_locs is not None:
            goal_loc = goal_locs[records.episode, records.goal_index]
        obs = EmbeddedObservation(embedding=frames, goal_embedding=self.segment_goals(encode, env_params, records),
                                  goal_loc=goal_loc)
        if replay_lib.replay_mode(self.cfg, train) == "parallel":
            return replay_lib.parallel_replay(self.cfg, variables, start, records, obs, key, train, remat, drop_prev)
        return replay_lib.scan_replay(self.cfg, variables, start, records, obs, key, train, remat, drop_prev)

    def segment_goals(self, encode, env_params, records: StepRecord) -> jnp.ndarray:
        """(T, B, D) `encode` of each step's goal panorama, once per distinct goal of the segment."""
        return goal_cache.segment_goal_embeddings(encode, env_params.goal_rgb, env_params.goal_depth, records.episode,
                                                  records.goal_index, GOAL_SLOTS_PER_ENV * records.action.shape[1])

    def replay_frame(self, encode, loc_variables, embed_goals: bool = True):
        """obs -> (F_vis of the current panoramas (B, D), with agent.goal_match and embed_goals F_loc
        of the goal panoramas (B, D) without gradient, else None): what a replay needs of each
        rendered step (embed_goals=False where the goals' F_loc comes from a pool table)."""
        if not self.cfg.goal_match or not embed_goals:
            return lambda obs: (encode(obs.current.rgb, obs.current.depth), None)
        if loc_variables is None:
            raise ValueError("agent.goal_match=true: Actor.replay needs loc_variables (F_loc's variables) to embed "
                             "the segment's goals; pass loc_variables=state.loc_variables.")
        return lambda obs: (encode(obs.current.rgb, obs.current.depth),
                            jax.lax.stop_gradient(self.localise(loc_variables, obs.goal)))


def sum_stats(stats: EpisodeStats) -> EpisodeStats:
    """Sums per-step `EpisodeStats` (T,) into one."""
    return jax.tree_util.tree_map(lambda x: x.sum(0), stats)
