"""The parallel-in-time replay: the branch before the LSTM batched over all T × B steps at once.

With forgetting off and an LTM that is not recurrent (nor random_node), nothing before the LSTM
depends on the recurrent state: the memory follows from the stored F_loc embeddings and flags
(`memory_tables`), and the map branch (goal fusion, GATv2 / GCN, decoders, fusion MLP) is a
function of one step's inputs alone.  The CNN-LSTM's frame stack is a window over the segment's
projected observations.  So that branch runs over chunks of ≈ `STEPS_PER_CHUNK` env-steps (vmapped
over time, rematerialised), only the previous-action embedding and the LSTM stay in a `lax.scan`,
and the heads run on the stacked LSTM outputs.  The result equals the step-by-step replay's in
outputs and gradients (same parameters, same per-step dropout keys).
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp

from memonav_jax.acting import memory_tables
from memonav_jax.agent import policy
from memonav_jax.agent.agent_config import AgentConfig
from memonav_jax.agent.observation import EmbeddedObservation
from memonav_jax.agent.policy import MapFeatures, MemoNavNet

ReplayMode = Literal["parallel", "scan"]
RECURRENT_LTM_MODES = ("recurrent", "random_node")  # the LTM input depends on state or a per-step draw
STEPS_PER_CHUNK = 2048  # env-steps of the map branch computed in one batch


def replay_mode(cfg: AgentConfig, train: bool) -> ReplayMode:
    """"parallel" where the branch before the LSTM depends on no recurrent state, else "scan".

    scan: cfg.replay == "scan"; forgetting active in this mode (`cfg.forgetting_active(train)`);
    ltm "recurrent" or "random_node".  parallel otherwise (cnnlstm included).
    """
    if cfg.replay == "scan":
        return "scan"
    if cfg.has_map and (cfg.forgetting_active(train) or cfg.ltm in RECURRENT_LTM_MODES):
        return "scan"
    return "parallel"


def parallel_replay(cfg: AgentConfig, variables: dict, start: policy.AgentState, records, obs: EmbeddedObservation,
                    key, train: bool = True, remat: bool = True, drop_prev=None) -> policy.PolicyOutput:
    """The agent's outputs (T, B, ...) along a stored segment, the map branch batched over time.

    start: AgentState (B, ...) before the segment; records: StepRecord (T, B) (loc, episode_start,
    goal_changed, action are read); obs: EmbeddedObservation (T, B, D) of each step, the F_vis
    embeddings of the current and goal panoramas and, required with cfg.goal_match (else unused),
    goal_loc the F_loc embeddings of each step's goal; key: split into one key per step as the
    step-by-step replay does; drop_prev: None or (T, B) bool, steps whose previous action is hidden
    from the policy (fed as NO_ACTION, as at an episode start: `hide_previous_actions`).
    """
    if replay_mode(cfg, train) != "parallel":
        raise ValueError(f"the parallel replay is not exact for this config (ltm={cfg.ltm!r}, forgetting "
                         f"active={cfg.forgetting_active(train)}, replay={cfg.replay!r}); use the scan replay.")
    _check_goal_locs(cfg, obs.goal_loc, records.loc.shape)
    keys = jax.random.split(key, records.action.shape[0])
    frames, goals = obs.embedding, obs.goal_embedding
    if cfg.has_map:
        mapped = map_branch(cfg, variables, start, records, frames, goals, keys, train, remat, obs.goal_loc)
    else:
        mapped = frame_branch(cfg, variables, start, records, frames, goals, keys, train, remat)
    prev_action = jnp.concatenate([start.prev_action[None], records.action[:-1]], axis=0)
    prev_action = hide_previous_actions(prev_action, drop_prev)
    x = lstm_over_time(cfg, variables, start, mapped.x, prev_action, records.episode_start)
    return jax.vmap(lambda h, m: MemoNavNet(cfg).apply(variables, h, m, method=MemoNavNet.heads))(x, mapped)


def scan_replay(cfg: AgentConfig, variables: dict, start: policy.AgentState, records, obs: EmbeddedObservation,
                key, train: bool = True, remat: bool = True, drop_prev=None) -> policy.PolicyOutput:
    """The step-by-step replay: `policy.agent_step` in a `lax.scan` over the segment (T, B).

    Arguments as `parallel_replay`; valid for every config (forgetting, recurrent LTM included).
    """
    _check_goal_locs(cfg, obs.goal_loc, records.loc.shape)
    drop_prev = jnp.zeros(records.action.shape, bool) if drop_prev is None else drop_prev

    def body(state, xs):
        rec, step_obs, k, hidden = xs
        state = state.replace(prev_action=hide_previous_actions(state.prev_action, hidden))
        out, state = policy.agent_step(variables, state, step_obs, rec.loc, rec.episode_start, rec.goal_changed,
                                       cfg, k, train=train)
        return state.replace(prev_action=rec.action), out

    if remat:
        body = jax.checkpoint(body)
    keys = jax.random.split(key, records.action.shape[0])
    return jax.lax.scan(body, start, (records, obs, keys, drop_prev))[1]


def hide_previous_actions(prev_action: jnp.ndarray, hidden) -> jnp.ndarray:
    """prev_action (...) int32 with NO_ACTION where ``hidden`` (same shape, bool; None: none hidden).

    The previous-action dropout of imitation (`BCConfig.prev_action_dropout`): a policy that sees
    the expert's previous action learns to repeat it (the expert's previous action alone predicts
    its next one well), and then, acting on its own, keeps repeating its own mistakes.
    """
    if hidden is None:
        return prev_action
    return jnp.where(hidden, policy.NO_ACTION, prev_action).astype(prev_action.dtype)


def _check_goal_locs(cfg: AgentConfig, goal_loc, loc_shape) -> None:
    if cfg.goal_match and (goal_loc is None or goal_loc.shape != tuple(loc_shape)):
        got = None if goal_loc is None else goal_loc.shape
        raise ValueError(f"agent.goal_match=true: the replay needs obs.goal_loc, the (T, B, D) = {tuple(loc_shape)} "
                         f"F_loc embeddings of each step's goal, got {got}.")


def chunk_steps(steps: int, batch: int, per_chunk: int | None = None) -> int:
    """Time steps per chunk of a `lax.map` over a (steps, batch) segment: the largest divisor of
    `steps` whose chunk holds at most `per_chunk` (default `STEPS_PER_CHUNK`) env-steps, at least 1.

    A divisor, because `lax.map(..., batch_size=n)` traces its body a second time for the
    remainder when n does not divide the length: a second copy of the whole branch to compile.
    """
    target = max(1, min(steps, (STEPS_PER_CHUNK if per_chunk is None else per_chunk) // batch))
    return next(n for n in range(target, 0, -1) if steps % n == 0)


def map_branch(cfg, variables, start, records, frames, goals, keys, train, remat, goal_locs=None) -> MapFeatures:
    """memonav / vgm: `MemoNavNet.map_features` of every step, memories gathered from the tables."""
    tables = memory_tables.build_tables(start.memory, start.step, records.loc, records.episode_start,
                                        records.goal_changed, cfg.memory_config())
    sources = jax.lax.stop_gradient(memory_tables.segment_sources(start.memory, records.loc))
    net = MemoNavNet(cfg)

    def one_step(xs):
        table, e_cur, e_goal, episode_start, k, loc, goal_loc = xs
        memory = memory_tables.memory_at(table, sources)
        match = (loc, goal_loc) if cfg.goal_match else None
        return net.apply(variables, e_cur, e_goal, memory, table.step, start.ltm, episode_start, train, False,
                         match, rngs=policy.step_rngs(k, train), method=MemoNavNet.map_features)

    fn = jax.checkpoint(one_step) if remat else one_step
    steps, batch = records.action.shape
    if goal_locs is None:
        goal_locs = jnp.zeros((steps, batch, 0), jnp.float32)
    return jax.lax.map(fn, (tables, frames, goals, records.episode_start, keys, records.loc, goal_locs),
                       batch_size=chunk_steps(steps, batch))


def frame_branch(cfg, variables, start, records, frames, goals, keys, train, remat) -> MapFeatures:
    """cnnlstm: the projected observations of every step, then each step's window of the last F."""
    del keys, train  # the frame branch has no dropout
    net = MemoNavNet(cfg)
    steps, batch = records.action.shape
    step = step_counters(start.step, records.episode_start)
    project = lambda e_cur, e_goal, t: net.apply(variables, e_cur, e_goal, t, method=MemoNavNet.frame_input)
    projected = jax.vmap(project)(frames, goals, step)
    windows = frame_windows(start.frames, projected, records.episode_start)

    def one_step(xs):
        e_cur, e_goal, window = xs
        return net.apply(variables, e_cur, e_goal, window, method=MemoNavNet.frame_features)

    fn = jax.checkpoint(one_step) if remat else one_step
    return jax.lax.map(fn, (frames, goals, windows), batch_size=chunk_steps(steps, batch))


def step_counters(start_step: jnp.ndarray, episode_start: jnp.ndarray) -> jnp.ndarray:
    """(T, B) int32 time since the episode start of each step (as `policy.agent_step` counts)."""
    def body(step, starts):
        step = jnp.where(starts, 0, step + 1).astype(jnp.int32)
        return step, step

    return jax.lax.scan(body, jnp.asarray(start_step, jnp.int32), episode_start)[1]


def frame_windows(start_frames: jnp.ndarray, projected: jnp.ndarray, episode_start: jnp.ndarray) -> jnp.ndarray:
    """(T, B, F, H) the CNN-LSTM frame stack of each step, zero before the step's episode start.

    start_frames (B, F, H): the stack before the segment; projected (T, B, H) each step's newest frame.
    """
    steps, num_frames = projected.shape[0], start_frames.shape[1]
    sequence = jnp.concatenate([jnp.swapaxes(start_frames, 0, 1), projected], axis=0)  # (F + T, B, H)
    times = jnp.arange(steps)[:, None] + 1 + jnp.arange(num_frames)[None]  # sequence index, time + F
    since = jnp.where(episode_start, jnp.arange(steps)[:, None], -num_frames - 1)
    last_start = jax.lax.cummax(since, axis=0)  # (T, B)
    kept = (times[:, :, None] - num_frames) >= last_start[:, None, :]  # (T, F, B)
    windows = jnp.where(kept[..., None], sequence[times], 0.0)  # (T, F, B, H)
    return jnp.swapaxes(windows, 1, 2)


def lstm_over_time(cfg, variables, start, x, prev_action, episode_start) -> jnp.ndarray:
    """The previous-action embedding and the LSTM over time: x (T, B, X) -> (T, B, H)."""
    net = MemoNavNet(cfg)

    def body(carry, xs):
        h, c = carry
        x_t, action, starts = xs
        out, h, c = net.apply(variables, x_t, action, h, c, starts, method=MemoNavNet.recurrent_step)
        return (h, c), out

    return jax.lax.scan(body, (start.lstm_h, start.lstm_c), (x, prev_action, episode_start))[1]
