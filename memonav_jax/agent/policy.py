"""The navigation agents (MemoNav, VGM, CNN-LSTM) assembled from their parts, and the agent step.

`MemoNavNet` is one Flax module for every variant (it branches on the static `AgentConfig`).
Per step (paper Algorithm 1, REFERENCE.md §5–§8), for the map-based variants:

    e_cur, e_goal = F_vis(obs), F_vis(goal)                       shared weights
    v_i  = MLP([m_i + PE(τ_i), e_goal])                           τ_i = step − last_visit_i
    W    = graph({v_i retained} ∪ {LTM})                          GATv2 (or GCN); LTM last node
    keys = [LTM out] + [W_i + PE(τ_i)]                             masked by retained
    f_goal, α = D_goal(e_goal, keys);  f_cur = D_cur(e_cur, keys)
    x    = LSTM([MLP([f_cur, f_goal, e_cur]), Embed(prev action)]) → actor, critic
    aux  = have_been(f_cur), distance([f_cur, f_goal])

`agent_step` wraps it into the pure per-step function: memory update with the (frozen, caller
computed) F_loc embedding, the network with the forget mask of the previous step, then forgetting
by this step's goal attention (it takes effect one step late, REFERENCE.md §7.6).

Departures from the paper / reference code, with reasons:
- The LTM (global node) links only to retained nodes; the reference also links it to forgotten
  and (in batched training) to padded slots (REFERENCE §7.3).  Ours: padded and forgotten slots
  must not influence any output (DESIGN.md "Forgetting"); the masking is in `graph.py`.
- The recurrent LTM ("respawn") restarts from zero at every episode start, also in PPO rollouts;
  the reference carries it across episodes during rollouts and resets it every 256 steps.  Ours
  follows the paper (an episode's LTM aggregates that episode's STM), and the network's output
  then depends only on the stored state and the flags, so replays reproduce rollouts.
- random_node / mean_stm (paper Table 4) take the goal-fused STM features (the graph's inputs);
  the paper says "STM feature" without naming the stage.  The random node is drawn uniformly
  among retained nodes at every step, in training and evaluation alike ('ltm' RNG stream).
- The LTM key is token 0 of the decoders (as in the reference); in the graph it is the last node
  (`graph.with_global_node`); the order is immaterial to the result.
- GATv2 runs over padded neighbour lists (`graph_impl="neighbours"`, width `max_degree`, most
  recently visited neighbours kept); `graph_impl="dense"` is the reference's full form.
- F_vis encodes the current and goal panoramas in one batch of 2B (so its running input
  statistics, when updated, see both at once, as the reference's two calls do in sequence).  The
  observation's type picks the path (`observation.py`): an `ImageObservation` is encoded in that
  one batch, a `CachedGoalObservation` brings the goal's embedding (rollouts' goal table), an
  `EmbeddedObservation` both (training replays batch F_vis over time).
- Policy fusion 3D → 2D → H (1536 → 1024 → 512 at paper sizes); the reference's fixed numbers.
- CNN-LSTM (paper supp. "Reproduction of CNNLSTM"): PE(step) is added to e_cur ("positional
  embeddings added to the encoded observations"), concat[e_goal, e_cur] → Linear(H); the last F of
  those (zeros before the episode start) → Linear(H) over their concatenation → ReLU → LSTM.
  Its aux heads read f_cur = e_cur and f_goal = e_goal.  Frames are H-sized (B, F, H).
- goal_match (beyond the paper, off in the paper's configs): s_node = cos(m_i, F_loc(goal)) (0 on
  slots not retained) is one more input column of the goal-fusion MLP of each node, and s_cur =
  cos(F_loc(current), F_loc(goal)) one more input of the policy-fusion MLP; the goal's F_loc
  embedding comes as obs.goal_loc.  Off, the parameter tree is the paper model's.
- goal_in_fusion (beyond the paper, off in the paper's configs): the policy-fusion MLP reads
  [f_cur, f_goal, e_cur, e_goal] (4D), so the goal's embedding meets the current one directly, as
  in F_vis's direction pretraining, instead of only through the node fusion and the decoders.
- direction_input (beyond the paper, off in the paper's configs): the direction head of F_vis's
  pretraining (`direction_head.DirectionHead`, copied in by the job, frozen) reads [e_cur, e_goal],
  and its (cos, sin) of the path's direction are two more input columns of the policy-fusion MLP
  (at unit scale, as goal_match's s_cur).  The head was fitted at random reachable poses, the
  states the learner reaches on its own, where the policy's state alone does not hold the direction.
  With direction_near the head's third output, the logit that the goal is within the success
  radius (pretrained with vis_pretrain.near_coef > 0), is a third column, for STOP.
- The action is not sampled here: the caller samples from `logits` and stores the executed action
  with `state.replace(prev_action=action)` (teacher forcing feeds the expert's action instead).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from memonav_jax.agent import memory as graph_memory
from memonav_jax.agent import observation
from memonav_jax.agent.agent_config import AgentConfig
from memonav_jax.agent.decoders import AttentionDecoder, Projection
from memonav_jax.agent.direction_head import DirectionHead
from memonav_jax.agent.encoders import VisualEncoder
from memonav_jax.agent.graph import GCN, GATv2, sinusoidal_time_encoding, split_global_node, with_global_node
from memonav_jax.agent.memory import GraphMemory
from memonav_jax.agent.observation import CachedGoalObservation, EmbeddedObservation, ImageObservation, Observation

NO_ACTION = -1  # prev_action before the first action of an episode (embedding row 0)
CNNLSTM_MEMORY_SLOTS = 2  # the CNN-LSTM keeps a placeholder memory of the minimum size


@struct.dataclass
class AgentState:
    """The agent's recurrent state; every field has a leading batch axis B.

    memory:         GraphMemory of (B, M, ...) arrays (M = capacity; 2 unused slots for cnnlstm).
    lstm_h, lstm_c: (B, L, H) float32 LSTM state per layer.
    ltm:            (B, D) float32 global-node input of the next step (recurrent LTM; else 0).
    prev_action:    (B,) int32 the action executed after the last step (NO_ACTION = none yet).
    goal_attention: (B, M) float32 goal-decoder attention over map slots of the last step.
    frames:         (B, F, H) float32 the last F projected observations (cnnlstm; else 0).
    step:           (B,) int32 time since episode start of the last processed observation.
    """

    memory: GraphMemory
    lstm_h: jnp.ndarray
    lstm_c: jnp.ndarray
    ltm: jnp.ndarray
    prev_action: jnp.ndarray
    goal_attention: jnp.ndarray
    frames: jnp.ndarray
    step: jnp.ndarray


@struct.dataclass
class PolicyOutput:
    """What the network gives per step (leading B; add T in front for sequences).

    logits (B, A), value (B,), have_been_logit (B,), distance_logit (B,): float32.
    goal_attention: (B, M) goal-decoder attention over the map slots only (0 on padded and
    forgotten slots and for cnnlstm).  ltm_out: (B, D) global-node output (0 without an LTM).
    bearing: (B, 2) the bearing head's (cos, sin) of the path's direction (0 without the head).
    """

    logits: jnp.ndarray
    value: jnp.ndarray
    have_been_logit: jnp.ndarray
    distance_logit: jnp.ndarray
    goal_attention: jnp.ndarray
    ltm_out: jnp.ndarray
    bearing: jnp.ndarray


@struct.dataclass
class MapFeatures:
    """What the branch before the LSTM gives per step (leading B).

    x (B, X): the LSTM input without the action embedding (X = H).  f_cur, f_goal (B, D): the
    decoders' outputs (e_cur, e_goal for cnnlstm).  goal_attention (B, M), ltm_out (B, D) float32
    as in PolicyOutput.
    """

    x: jnp.ndarray
    f_cur: jnp.ndarray
    f_goal: jnp.ndarray
    goal_attention: jnp.ndarray
    ltm_out: jnp.ndarray


@struct.dataclass
class RecurrentCarry:
    """The network's new recurrent tensors: lstm_h, lstm_c (B, L, H), frames (B, F, H)."""

    lstm_h: jnp.ndarray
    lstm_c: jnp.ndarray
    frames: jnp.ndarray


def compute_dtype(cfg: AgentConfig) -> Any:
    """The jnp dtype of the network's activations."""
    return jnp.bfloat16 if cfg.compute_dtype == "bfloat16" else jnp.float32


def memory_slots(cfg: AgentConfig) -> int:
    """M, the number of memory slots the agent state holds."""
    return cfg.capacity if cfg.has_map else CNNLSTM_MEMORY_SLOTS


class MLP(nn.Module):
    """Dense layers with ReLU between them (and after the last one when `final_relu`)."""

    features: tuple[int, ...]
    final_relu: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray, shared: jnp.ndarray | None = None,
                 scalars: jnp.ndarray | None = None) -> jnp.ndarray:
        """x (..., D_in) -> (..., features[-1]).

        shared: optional (B, D_s) input common to every row of x (B, N, D_in); the result is the
        MLP of concat([x, broadcast(shared)], -1), with the first layer's shared half computed once
        per env instead of once per row (same parameters as the concatenated call).
        scalars: optional (..., S) columns between x and shared, S small: their share of the first
        layer is S scaled rows of its kernel added to x's product, so x's matrix product keeps
        D_in columns (same parameters and result as concatenating them).
        """
        for i, width in enumerate(self.features):
            if i == 0 and (shared is not None or scalars is not None):
                x = self._first_layer_with_extras(x, shared, scalars, width)
            else:
                x = nn.Dense(width, dtype=self.dtype, name=f"dense{i}")(x)
            if i < len(self.features) - 1 or self.final_relu:
                x = nn.relu(x)
        return x

    def _first_layer_with_extras(self, x, shared, scalars, width):
        rows, num_scalars = x.shape[-1], 0 if scalars is None else scalars.shape[-1]
        shared_rows = 0 if shared is None else shared.shape[-1]
        init = scalar_rows_at_unit_scale(nn.initializers.lecun_normal(), rows, num_scalars)
        kernel, bias = Projection(rows + num_scalars + shared_rows, width, init, name="dense0")()
        kernel, bias = kernel.astype(self.dtype), bias.astype(self.dtype)
        out = x.astype(self.dtype) @ kernel[:rows] + bias
        for j in range(num_scalars):
            out = out + scalars[..., j:j + 1].astype(self.dtype) * kernel[rows + j]
        if shared is not None:
            out = out + (shared.astype(self.dtype) @ kernel[rows + num_scalars:])[:, None]
        return out


def scalar_rows_at_unit_scale(base_init, start: int, count: int):
    """A kernel initialiser: ``base_init`` everywhere but rows [start, start + count), which are
    drawn as the kernel of a Dense layer of their own over the ``count`` scalar columns
    (LeCun normal, std 1/√count).

    A scalar input sharing the fan-in of D ≈ 1500 feature columns would start with weights of
    std 1/√D ≈ 0.026, and Adam moves a weight by about the learning rate per update, so at 1e-4
    it would need thousands of updates before it could sway the layer.  At unit scale its effect
    equals that of the feature columns together from the first update.  Returns init(key, shape,
    dtype) -> (in_features, features).
    """

    if count == 0:
        return base_init

    def init(key, shape, dtype=jnp.float32):
        k_base, k_rows = jax.random.split(key)
        rows = nn.initializers.lecun_normal()(k_rows, (count, shape[1]), dtype)
        return base_init(k_base, shape, dtype).at[start:start + count].set(rows)

    return init


class MemoNavNet(nn.Module):
    """The MemoNav / VGM / CNN-LSTM network (see the module docstring for the pipeline).

    Variables: 'params' and 'batch_stats' (F_vis input statistics).  RNG streams: 'dropout'
    (only when train) and 'ltm' (ltm="random_node" only).
    """

    cfg: AgentConfig

    def setup(self):
        cfg, dtype = self.cfg, compute_dtype(self.cfg)
        dim = cfg.embed_dim
        self.visual_encoder = VisualEncoder(cfg.vis_base_width, dim, tuple(cfg.vis_blocks), dtype=dtype)
        if cfg.has_map:
            self.goal_fusion = MLP((dim, dim), dtype=dtype)
            self.graph = self._make_graph(dtype)
            if cfg.ltm == "embedding":
                self.ltm_token = self.param("ltm_token", nn.initializers.zeros, (dim,), jnp.float32)
            decoder = dict(dim=dim, heads=cfg.heads, ffn=cfg.ffn, dropout=cfg.dropout, dtype=dtype)
            self.goal_decoder = AttentionDecoder(**decoder)
            self.cur_decoder = AttentionDecoder(**decoder)
            self.fusion = MLP((2 * dim, cfg.hidden), final_relu=True, dtype=dtype)
        else:
            self.frame_projection = nn.Dense(cfg.hidden, dtype=dtype)
            self.frame_condenser = nn.Dense(cfg.hidden, dtype=dtype)
        self.action_embedding = nn.Embed(cfg.num_actions + 1, cfg.action_embed)
        orthogonal = nn.initializers.orthogonal()
        self.lstm = [nn.OptimizedLSTMCell(cfg.hidden, kernel_init=orthogonal, recurrent_kernel_init=orthogonal,
                                          bias_init=nn.initializers.zeros, dtype=dtype)
                     for _ in range(cfg.lstm_layers)]
        self.actor = nn.Dense(cfg.num_actions, kernel_init=nn.initializers.orthogonal(0.01),
                              bias_init=nn.initializers.zeros, dtype=dtype)
        self.critic = nn.Dense(1, kernel_init=orthogonal, bias_init=nn.initializers.zeros, dtype=dtype)
        self.have_been_head = MLP((dim, 1), dtype=dtype)
        self.distance_head = MLP((dim, 1), dtype=dtype)
        if cfg.bearing_head:
            self.bearing_mlp = MLP((dim, 2), dtype=dtype)
        if cfg.direction_input:
            self.direction_head = DirectionHead(cfg.direction_width, 3 if cfg.direction_near else 2)

    def _make_graph(self, dtype):
        cfg = self.cfg
        if cfg.graph == "gcn":
            return GCN(cfg.embed_dim, cfg.graph_layers, cfg.dropout, dtype=dtype)
        return GATv2(cfg.embed_dim, cfg.graph_layers, cfg.dropout, cfg.max_degree, cfg.graph_impl,
                     cfg.graph_gather, dtype=dtype)

    def __call__(self, obs: Observation, state: AgentState, episode_start: jnp.ndarray, train: bool = False,
                 forgetting: bool = False, update_stats: bool = False, loc_embedding=None):
        """One step for a batch.

        obs: an `observation.Observation` of B envs (its type picks the F_vis path, `encode`).
        state: the AgentState of this step (memory already updated with this observation, step =
        its time).  episode_start (B,) bool zeroes the LSTM state, the previous action, the
        recurrent LTM and the frames.  forgetting: honour memory.forgotten (else every valid node
        is retained).  update_stats: update F_vis's input statistics (needs
        mutable=['batch_stats']).  loc_embedding: (B, D) F_loc embedding of the observation, read
        with obs.goal_loc (B, D) only when cfg.goal_match.  Returns (PolicyOutput, RecurrentCarry).
        """
        e_cur, e_goal = self.encode(obs, update_stats)
        if self.cfg.has_map:
            match = (loc_embedding, obs.goal_loc) if self.cfg.goal_match else None
            mapped = self.map_features(e_cur, e_goal, state.memory, state.step, state.ltm, episode_start, train,
                                       forgetting, match)
            frames = state.frames
        else:
            projected = self.frame_input(e_cur, e_goal, state.step)
            previous = jnp.where(episode_start[:, None, None], 0.0, state.frames)
            frames = jnp.concatenate([previous[:, 1:], projected[:, None]], axis=1)
            mapped = self.frame_features(e_cur, e_goal, frames)
        x, lstm_h, lstm_c = self.recurrent_step(mapped.x, state.prev_action, state.lstm_h, state.lstm_c,
                                                episode_start)
        out = self.heads(x, mapped)
        return out, RecurrentCarry(lstm_h=lstm_h, lstm_c=lstm_c, frames=frames)

    def encode(self, obs: Observation, update_stats: bool = False):
        """F_vis of the current and goal panoramas: -> (e_cur (B, D), e_goal (B, D)) float32.

        By the type of obs: EmbeddedObservation gives both as they are, CachedGoalObservation
        encodes the current panorama, ImageObservation both panoramas in one batch of 2B.
        """
        observation.check_kind(obs)
        if isinstance(obs, EmbeddedObservation):
            return obs.embedding, obs.goal_embedding
        if isinstance(obs, CachedGoalObservation):
            return self.visual_encoder(obs.current.rgb, obs.current.depth, update_stats), obs.goal_embedding
        rgb = jnp.concatenate([obs.current.rgb, obs.goal.rgb], axis=0)
        depth = jnp.concatenate([obs.current.depth, obs.goal.depth], axis=0)
        both = self.visual_encoder(rgb, depth, update_stats)
        return jnp.split(both, 2, axis=0)

    def encode_panoramas(self, rgb: jnp.ndarray, depth: jnp.ndarray) -> jnp.ndarray:
        """F_vis of panoramas (B, H, W, 3) uint8, (B, H, W, 1) -> (B, D), computed outside a step."""
        return self.visual_encoder(rgb, depth)

    def map_features(self, e_cur, e_goal, memory: GraphMemory, step, ltm, episode_start, train: bool = False,
                     forgetting: bool = False, match=None) -> "MapFeatures":
        """The map branch of one step (memonav, vgm): everything before the LSTM but the action.

        e_cur, e_goal (B, D); memory (B, M, ...) already updated with this observation; step (B,)
        int32; ltm (B, D) the recurrent LTM input (read only when ltm="recurrent"); episode_start
        (B,) bool.  match: (loc (B, D), goal_loc (B, D)) F_loc embeddings of the observation and the
        goal when cfg.goal_match, else None.  Depends on no recurrent state otherwise, so a replay
        can batch it over time.
        """
        mem = memory if forgetting else jax.vmap(graph_memory.restore_all)(memory)
        mask = jax.vmap(graph_memory.retained)(mem)
        adjacency = jax.vmap(graph_memory.retained_adjacency)(mem)
        time_code = sinusoidal_time_encoding(step[:, None] - mem.last_visit, self.cfg.embed_dim,
                                             self.cfg.time_table)
        s_cur = s_node = None
        if self.cfg.goal_match:
            s_cur, s_node = goal_match_inputs(match[0], match[1], mem.features, mask)
            s_cur, s_node = s_cur[:, None], s_node[..., None]
        nodes = self.goal_fusion(mem.features + time_code, shared=e_goal, scalars=s_node)
        nodes_out, ltm_out = self._working_memory(nodes, adjacency, mask, mem.last_visit, ltm,
                                                  episode_start, train)
        keys, key_mask = self._decoder_keys(nodes_out + time_code, ltm_out, mask)
        f_goal, goal_attention = self.goal_decoder(e_goal, keys, key_mask, train)
        f_cur, _ = self.cur_decoder(e_cur, keys, key_mask, train)
        goal_attention = goal_attention[:, 1:] if self.cfg.ltm_is_key else goal_attention
        fused = [f_cur, f_goal, e_cur] + ([e_goal] if self.cfg.goal_in_fusion else [])
        scalars = [s for s in (s_cur, self.direction_estimate(e_cur, e_goal)) if s is not None]
        x = self.fusion(jnp.concatenate(fused, axis=-1), scalars=jnp.concatenate(scalars, -1) if scalars else None)
        return MapFeatures(x=x, f_cur=f_cur, f_goal=f_goal, goal_attention=goal_attention.astype(jnp.float32),
                           ltm_out=ltm_out.astype(jnp.float32))

    def direction_estimate(self, e_cur, e_goal):
        """(B, 2) the frozen direction head's (cos, sin) of [e_cur, e_goal] (B, D) each (B, 3 with the
        near logit under agent.direction_near), with no gradient to the head or F_vis; None without
        agent.direction_input."""
        if not self.cfg.direction_input:
            return None
        both = jnp.concatenate([e_cur, e_goal], axis=-1).astype(jnp.float32)
        return jax.lax.stop_gradient(self.direction_head(jax.lax.stop_gradient(both)))

    def _working_memory(self, nodes, adjacency, mask, last_visit, ltm, episode_start, train):
        """Graph over retained nodes (+ LTM): -> (nodes_out (B, M, D), ltm_out (B, D))."""
        priority = last_visit.astype(jnp.float32)
        if not self.cfg.has_ltm:
            return self._run_graph(nodes, adjacency, mask, train, priority, False), jnp.zeros_like(nodes[:, 0])
        ltm_in = self._ltm_input(nodes, mask, ltm, episode_start)
        x, adjacency, mask = with_global_node(nodes, adjacency, mask, ltm_in)
        return split_global_node(self._run_graph(x, adjacency, mask, train, priority, True))

    def _run_graph(self, x, adjacency, mask, train, priority, global_node):
        if self.cfg.graph == "gcn":
            return self.graph(x, adjacency, mask, train)
        return self.graph(x, adjacency, mask, train, priority=priority, global_node=global_node)

    def _ltm_input(self, nodes, mask, ltm, episode_start):
        """The global node's input (B, D) for the configured LTM mode."""
        mode, batch = self.cfg.ltm, nodes.shape[0]
        if mode == "embedding":
            return jnp.broadcast_to(self.ltm_token, (batch, nodes.shape[-1])).astype(nodes.dtype)
        if mode == "recurrent":
            return jnp.where(episode_start[:, None], 0.0, ltm).astype(nodes.dtype)
        if mode == "mean_stm":
            total = jnp.where(mask[..., None], nodes, 0.0).sum(axis=1)
            return total / jnp.maximum(mask.sum(axis=1, keepdims=True), 1).astype(nodes.dtype)
        return random_retained_node(self.make_rng("ltm"), nodes, mask)

    def _decoder_keys(self, nodes_out, ltm_out, mask):
        """-> (keys (B, [1+]M, D), key_mask (B, [1+]M) bool); LTM first when it is a WM key."""
        if not self.cfg.ltm_is_key:
            return nodes_out, mask
        keys = jnp.concatenate([ltm_out[:, None].astype(nodes_out.dtype), nodes_out], axis=1)
        return keys, jnp.concatenate([jnp.ones_like(mask[:, :1]), mask], axis=1)

    def frame_input(self, e_cur, e_goal, step) -> jnp.ndarray:
        """CNN-LSTM: the projected observation (B, H) float32 of one step (the newest frame)."""
        e_cur = e_cur + sinusoidal_time_encoding(step, self.cfg.embed_dim, self.cfg.time_table)
        return self.frame_projection(jnp.concatenate([e_goal, e_cur], axis=-1)).astype(jnp.float32)

    def frame_features(self, e_cur, e_goal, frames) -> "MapFeatures":
        """CNN-LSTM: the LSTM input from the last F frames (B, F, H); f_cur = e_cur, f_goal = e_goal."""
        x = nn.relu(self.frame_condenser(frames.reshape(frames.shape[0], -1)))
        batch = e_cur.shape[0]
        return MapFeatures(x=x, f_cur=e_cur, f_goal=e_goal,
                           goal_attention=jnp.zeros((batch, CNNLSTM_MEMORY_SLOTS), jnp.float32),
                           ltm_out=jnp.zeros(e_cur.shape, jnp.float32))

    def recurrent_step(self, x, prev_action, lstm_h, lstm_c, episode_start):
        """The previous-action embedding and the stacked LSTM of one step.

        x (B, X) the branch output; prev_action (B,) int32; lstm_h, lstm_c (B, L, H); episode_start
        (B,) bool zeroes the action and the LSTM state.  -> (out (B, H), h (B, L, H), c (B, L, H)).
        """
        x = jnp.concatenate([x, self._previous_action(prev_action, episode_start)], axis=-1)
        return self._recurrent(x, lstm_h, lstm_c, episode_start)

    def _previous_action(self, prev_action, episode_start):
        index = jnp.where(episode_start, 0, prev_action + 1)
        return self.action_embedding(index.astype(jnp.int32)).astype(jnp.float32)

    def _recurrent(self, x, lstm_h, lstm_c, episode_start):
        """Stacked LSTM, state zeroed at episode start: -> (out (B, H), h (B, L, H), c (B, L, H))."""
        keep = ~episode_start[:, None, None]
        lstm_h, lstm_c = jnp.where(keep, lstm_h, 0.0), jnp.where(keep, lstm_c, 0.0)
        hs, cs = [], []
        for layer, cell in enumerate(self.lstm):
            (c, h), x = cell((lstm_c[:, layer], lstm_h[:, layer]), x)
            cs.append(c.astype(jnp.float32))
            hs.append(h.astype(jnp.float32))
        return x.astype(jnp.float32), jnp.stack(hs, axis=1), jnp.stack(cs, axis=1)

    def heads(self, x, mapped: "MapFeatures") -> PolicyOutput:
        """Actor, critic (on the LSTM output x (B, H)) and the aux heads (on f_cur, f_goal)."""
        as_f32 = lambda y: y.astype(jnp.float32)
        f_cur, f_goal = mapped.f_cur, mapped.f_goal
        return PolicyOutput(
            logits=as_f32(self.actor(x)),
            value=as_f32(self.critic(x)[:, 0]),
            have_been_logit=as_f32(self.have_been_head(f_cur)[:, 0]),
            distance_logit=as_f32(self.distance_head(jnp.concatenate([f_cur, f_goal], axis=-1))[:, 0]),
            goal_attention=mapped.goal_attention,
            ltm_out=mapped.ltm_out,
            bearing=as_f32(self.bearing_mlp(x)) if self.cfg.bearing_head else jnp.zeros((x.shape[0], 2), jnp.float32),
        )


def goal_match_inputs(loc, goal_loc, node_features, retained):
    """The goal_match similarities: loc, goal_loc (B, D) F_loc embeddings of the observation and
    the goal; node_features (B, M, D) the memory's (unit) F_loc embeddings; retained (B, M) bool.

    -> (s_cur (B,) = cos(loc, goal_loc), s_node (B, M) = cos(node, goal_loc), 0 where not retained)
    float32.
    """
    unit = lambda x: x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
    goal = unit(jnp.asarray(goal_loc, jnp.float32))
    s_cur = jnp.sum(unit(jnp.asarray(loc, jnp.float32)) * goal, axis=-1)
    s_node = jnp.einsum("bmd,bd->bm", unit(node_features.astype(jnp.float32)), goal,
                        precision=jax.lax.Precision.HIGHEST)
    return s_cur, jnp.where(retained, s_node, 0.0)


def random_retained_node(key, nodes: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """A uniformly chosen retained row of nodes (B, M, D) per env (zeros where none): -> (B, D)."""
    logits = jnp.where(mask, 0.0, -jnp.inf)
    choice = jax.random.categorical(key, jnp.where(mask.any(axis=1, keepdims=True), logits, 0.0))
    picked = jnp.take_along_axis(nodes, choice[:, None, None], axis=1)[:, 0]
    return jnp.where(mask.any(axis=1, keepdims=True), picked, 0.0)


def initial_agent_state(cfg: AgentConfig, batch: int) -> AgentState:
    """The state before any step: empty memories, zero LSTM / LTM / frames, no previous action."""
    if not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive int (the number of envs), got {batch!r}.")
    empty = graph_memory.empty_memory(memory_slots(cfg), cfg.embed_dim)
    memory = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), empty)
    lstm = jnp.zeros((batch, cfg.lstm_layers, cfg.hidden), jnp.float32)
    return AgentState(
        memory=memory,
        lstm_h=lstm,
        lstm_c=lstm,
        ltm=jnp.zeros((batch, cfg.embed_dim), jnp.float32),
        prev_action=jnp.full((batch,), NO_ACTION, jnp.int32),
        goal_attention=jnp.zeros((batch, memory_slots(cfg)), jnp.float32),
        frames=jnp.zeros((batch, cfg.frames, cfg.hidden), jnp.float32),
        step=jnp.zeros((batch,), jnp.int32),
    )


def dummy_observation(batch: int, obs_shape: tuple[int, int], goal_loc_dim: int | None = None) -> ImageObservation:
    """An all-zero ImageObservation of `batch` panoramas of obs_shape (H, W), with a zero
    goal_loc (B, goal_loc_dim) when goal_loc_dim is given (cfg.goal_match)."""
    height, width = _checked_obs_shape(obs_shape)
    panorama = observation.Panorama(rgb=jnp.zeros((batch, height, width, 3), jnp.uint8),
                                    depth=jnp.zeros((batch, height, width, 1), jnp.float32))
    goal_loc = None if goal_loc_dim is None else jnp.zeros((batch, goal_loc_dim), jnp.float32)
    return ImageObservation(current=panorama, goal=panorama, goal_loc=goal_loc)


def init_params(cfg: AgentConfig, key, obs_shape: tuple[int, int] = (64, 252)) -> dict:
    """Fresh network variables {'params', 'batch_stats'} for panoramas of obs_shape (H, W)."""
    k_params, k_dropout, k_ltm = jax.random.split(key, 3)
    state = initial_agent_state(cfg, 1)
    rngs = {"params": k_params, "dropout": k_dropout, "ltm": k_ltm}
    obs = dummy_observation(1, obs_shape, cfg.embed_dim if cfg.goal_match else None)
    loc = jnp.zeros((1, cfg.embed_dim), jnp.float32) if cfg.goal_match else None
    return MemoNavNet(cfg).init(rngs, obs, state, jnp.ones((1,), bool), loc_embedding=loc)


def agent_step(params: dict, state: AgentState, obs: Observation, loc_embedding, episode_start, goal_changed,
               cfg: AgentConfig, key, train: bool = False, forgetting: bool | None = None, forget_fraction=None):
    """One pure agent step for a batch of B envs.

    params: the variables {'params', 'batch_stats'}.  state: AgentState of the previous step.
    obs: an `observation.Observation` of the B envs (with goal_match, obs.goal_loc (B, D) too;
    checked by its `validate`).  loc_embedding: (B, D) F_loc embedding of obs (ignored, may be
    None, for cnnlstm).  episode_start, goal_changed: (B,) bool.  key: PRNG key (dropout when
    train; the random_node LTM).  train, forgetting: static Python bools; forgetting None →
    cfg.forgetting_active(train).  forget_fraction: optional (B,) per-env p in [0, 1) instead of
    cfg.forget_fraction (the forgetting sweep runs every p in one batch).
    Order: step_memory (localise; reset at episode start; restore
    all on goal change) → network with the forget mask left by the previous step → if forgetting,
    forget_lowest(memory, this step's goal attention) for the next step.
    Returns (PolicyOutput, new AgentState).  The new state keeps the old prev_action: set the
    executed action with `state.replace(prev_action=action)`.  Batch statistics are not updated.
    """
    forgetting = _resolve_forgetting(cfg, train, forgetting)
    episode_start, goal_changed = _checked_flags(state, episode_start, goal_changed)
    observation.validate(obs, cfg, state.step.shape[0])
    step = jnp.where(episode_start, 0, state.step + 1).astype(jnp.int32)
    memory = state.memory
    if cfg.has_map:
        memory = update_memory(memory, loc_embedding, step, episode_start, goal_changed, cfg)
    current = state.replace(memory=memory, step=step)
    out, carry = MemoNavNet(cfg).apply(params, obs, current, episode_start, train=train,
                                       forgetting=forgetting, rngs=step_rngs(key, train),
                                       loc_embedding=loc_embedding if cfg.goal_match else None)
    if forgetting:
        fraction = cfg.forget_fraction if forget_fraction is None else forget_fraction
        memory = jax.vmap(graph_memory.forget_lowest, in_axes=(0, 0, None if forget_fraction is None else 0))(
            memory, out.goal_attention, fraction)
    new_state = current.replace(
        memory=memory, lstm_h=carry.lstm_h, lstm_c=carry.lstm_c, frames=carry.frames,
        ltm=out.ltm_out if cfg.ltm == "recurrent" else current.ltm, goal_attention=out.goal_attention)
    return out, new_state


def update_memory(memory: GraphMemory, loc_embedding, step, episode_start, goal_changed,
                  cfg: AgentConfig) -> GraphMemory:
    """vmapped `memory.step_memory`: memory (B, ...), loc_embedding (B, D), step/flags (B,)."""
    loc_embedding = jnp.asarray(loc_embedding) if loc_embedding is not None else None
    expected = (step.shape[0], cfg.embed_dim)
    if loc_embedding is None or loc_embedding.shape != expected:
        got = None if loc_embedding is None else loc_embedding.shape
        raise ValueError(f"loc_embedding must be the (B, D) = {expected} F_loc embeddings of the "
                         f"observations, got {got}.")
    update = jax.vmap(graph_memory.step_memory, in_axes=(0, 0, 0, 0, 0, None))
    memory, _ = update(memory, loc_embedding, step, episode_start, goal_changed, cfg.memory_config())
    return memory


def _resolve_forgetting(cfg: AgentConfig, train: bool, forgetting: bool | None) -> bool:
    if forgetting is None:
        return cfg.forgetting_active(train)
    if not isinstance(forgetting, bool):
        raise ValueError(f"forgetting must be a static Python bool or None, got {forgetting!r}.")
    if forgetting and not cfg.has_map:
        raise ValueError("forgetting=True needs a map-based variant (memonav or vgm), not cnnlstm.")
    return forgetting


def step_rngs(key, train: bool) -> dict:
    """The RNG streams of one agent step from its key: dropout (only when train) and ltm."""
    k_dropout, k_ltm = jax.random.split(key)
    return {"dropout": k_dropout, "ltm": k_ltm} if train else {"ltm": k_ltm}


def _checked_flags(state: AgentState, episode_start, goal_changed):
    batch = state.step.shape
    flags = []
    for name, flag in (("episode_start", episode_start), ("goal_changed", goal_changed)):
        flag = jnp.asarray(flag)
        if flag.shape != batch:
            raise ValueError(f"{name} must be a (B,) = {batch} bool array, one flag per env, got shape "
                             f"{flag.shape}.")
        flags.append(flag.astype(bool))
    return flags


def _checked_obs_shape(obs_shape) -> tuple[int, int]:
    if len(obs_shape) != 2 or any(not isinstance(n, int) or n < 1 for n in obs_shape):
        raise ValueError(f"obs_shape must be (H, W) positive ints, e.g. (64, 252), got {obs_shape!r}.")
    return tuple(obs_shape)


def encode_panoramas(variables: dict, cfg: AgentConfig, rgb: jnp.ndarray, depth: jnp.ndarray) -> jnp.ndarray:
    """F_vis of panoramas: rgb (N, H, W, 3) uint8, depth (N, H, W, 1) -> (N, D) float32.

    Equal to the e_cur / e_goal `MemoNavNet` computes from the same images (F_vis has no dropout
    and its input statistics are read, not updated), so it can be computed outside the step and
    passed in an `EmbeddedObservation` / `CachedGoalObservation`.
    """
    return MemoNavNet(cfg).apply(variables, rgb, depth.astype(jnp.float32), method=MemoNavNet.encode_panoramas)
