"""Settings of the navigation agent (MemoNav, VGM, CNN-LSTM) and the paper's ablation presets.

`variant_config(name)` gives the three agents of the paper's Table 1; `ablation_config(name)` gives
the rows of its component ablation (Table 3) and LTM ablation (Table 4).  In a config file or an
override, `agent.variant: vgm` applies the same preset, and keys given next to it override it
(`AgentConfig.config_preset`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, Literal, get_args

from memonav_jax import configlib
from memonav_jax.agent.graph import GATv2Gather as GraphGather
from memonav_jax.agent.graph import GATv2Impl as GraphImpl
from memonav_jax.agent.memory import MemoryConfig

Variant = Literal["memonav", "vgm", "cnnlstm"]
Graph = Literal["gatv2", "gcn"]
LTMMode = Literal["embedding", "recurrent", "none", "random_node", "mean_stm"]
ComputeDtype = Literal["float32", "bfloat16"]
ReplayChoice = Literal["auto", "scan"]
DistanceLoss = Literal["mse", "bce"]
VARIANTS = get_args(Variant)


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Every setting of the agent network and of its memory bookkeeping.

    variant:          "memonav" | "vgm" (both map-based; only the preset name differs) | "cnnlstm"
                      (no map: the last `frames` observations condensed into the LSTM input).
    graph:            "gatv2" (MemoNav's WM) | "gcn" (VGM's graph encoder).
    ltm:              the global node. "embedding": learned zero-init token re-inserted every step
                      (the MemoNav config); "recurrent": zero at episode start, the previous step's
                      global-node output fed back; "none": no global node (VGM); "random_node": a
                      randomly chosen retained STM feature in place of the LTM; "mean_stm": the mean
                      of the retained STM features in place of the LTM (paper Table 4 rows 3, 4).
    ltm_in_wm:        False = "LTM excluded from the WM": the LTM takes part in the graph but is not
                      a decoder key (paper Table 4 row 2).
    forgetting:       drop the lowest-attention fraction of nodes (at evaluation; see
                      `train_forgetting`).
    forget_fraction:  p, the fraction ⌊p·N⌋ of map nodes forgotten.
    train_forgetting: also forget during training rollouts (off in the paper).
    capacity:         memory slots M.
    similarity_threshold: cosine similarity of F_loc embeddings above which localisation matches.
    embed_dim:        D, the output size of F_loc and F_vis, the graph, decoders and aux heads.
    hidden:           LSTM hidden size H (also the policy-fusion output).
    vis_blocks:       BasicBlocks per stage of F_vis (ResNet-18: (2, 2, 2, 2)).
    graph_layers:     GATv2 / GCN layers (3 in both references).
    graph_impl:       GATv2 implementation: "neighbours" (padded lists of width max_degree) |
                      "dense" (masked N×N, the reference); graph_gather: "onehot" | "index".
    time_table:       entries of the sinusoidal time-encoding table (τ is clipped into it).
    frames:           F, observations condensed per step by the CNN-LSTM.
    compute_dtype:    dtype of the network's activations; parameters stay float32.
    replay:           "auto": training replays batch the map branch over time where that is exact
                      (`acting.replay.replay_mode`); "scan": always the step-by-step replay.
    goal_match:       beyond the paper: the policy also gets the F_loc cosine similarity of the
                      current view and of each memory node to the goal (map-based variants only).
    goal_in_fusion:   beyond the paper: e_goal itself is one more input of the policy-fusion MLP
                      ([f_cur, f_goal, e_cur, e_goal]), so the policy can compare the goal's
                      embedding with the current one directly (map-based variants only).
    direction_input:  beyond the paper: the policy keeps the direction head of F_vis's pretraining
                      (frozen; `vis_pretrain`) and reads its (cos, sin) of the path's direction as
                      two more policy-fusion inputs (map-based variants only).
    direction_width:  that head's hidden width (equal to vis_pretrain.head_width).
    direction_near:   with direction_input, the policy also reads the head's third output, the
                      logit of "the goal is within the success radius" that the pretraining fits
                      when vis_pretrain.near_coef > 0: one more policy-fusion input, for STOP.
    bearing_head:     beyond the paper, training only: an auxiliary head on the LSTM output that
                      predicts (cos, sin) of the shortest path's direction relative to the agent's
                      heading (`geodesic.best_heading_offset`); trained where a stage's
                      `bearing_coef` > 0, never read by the policy.
    distance_loss:    the target-distance head's loss against max(1 − d/2, 0): "mse" of its sigmoid
                      (the reference, REFERENCE §8) | "bce", beyond the paper: binary cross-entropy
                      with the score as a soft label.  Both are least where the sigmoid equals the
                      score; MSE's gradient is damped by the sigmoid's slope, p(1 − p), which is
                      ≈ 0.04 where the head predicts the far-away mean.
    """

    variant: Variant = "memonav"
    graph: Graph = "gatv2"
    ltm: LTMMode = "embedding"
    ltm_in_wm: bool = True
    forgetting: bool = True
    forget_fraction: float = 0.2
    train_forgetting: bool = False
    capacity: int = 100
    similarity_threshold: float = 0.75
    embed_dim: int = 512
    hidden: int = 512
    lstm_layers: int = 2
    action_embed: int = 32
    num_actions: int = 4
    vis_base_width: int = 32
    loc_base_width: int = 64
    heads: int = 4
    ffn: int = 1024
    dropout: float = 0.1
    vis_blocks: tuple[int, ...] = (2, 2, 2, 2)
    graph_layers: int = 3
    max_degree: int = 8
    graph_impl: GraphImpl = "neighbours"
    graph_gather: GraphGather = "onehot"
    time_table: int = 510
    frames: int = 4
    compute_dtype: ComputeDtype = "float32"
    replay: ReplayChoice = "auto"
    goal_match: bool = False
    goal_in_fusion: bool = False
    direction_input: bool = False
    direction_width: int = 64
    direction_near: bool = False
    bearing_head: bool = False
    distance_loss: DistanceLoss = "mse"

    def __post_init__(self):
        configlib.check_choices(self, "agent")
        for name in ("capacity", "embed_dim", "hidden", "lstm_layers", "action_embed",
                     "num_actions", "vis_base_width", "loc_base_width", "heads", "ffn",
                     "graph_layers", "max_degree", "time_table", "frames", "direction_width"):
            _check_positive_int(name, getattr(self, name))
        _check_consistency(self)

    @property
    def has_map(self) -> bool:
        """True for the graph-memory agents (memonav, vgm)."""
        return self.variant != "cnnlstm"

    @property
    def has_ltm(self) -> bool:
        """True when a global node takes part in the graph."""
        return self.has_map and self.ltm != "none"

    @property
    def ltm_is_key(self) -> bool:
        """True when the LTM output is a decoder key (token 0) of the working memory."""
        return self.has_ltm and self.ltm_in_wm

    def forgetting_active(self, train: bool) -> bool:
        """Whether forgetting runs in a step in this mode (training only with train_forgetting)."""
        return self.has_map and self.forgetting and (self.train_forgetting or not train)

    def memory_config(self) -> MemoryConfig:
        """The graph-memory settings implied by this config (capacity, threshold, fraction)."""
        return MemoryConfig(capacity=self.capacity, threshold=self.similarity_threshold,
                            forget_fraction=self.forget_fraction)

    def replace(self, **overrides: Any) -> "AgentConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **overrides)

    @classmethod
    def config_preset(cls, given: Mapping[str, Any], base: AgentConfig | None) -> dict[str, Any]:
        """The preset of the variant named in `given` for the keys not in it (configlib hook).

        Empty when `given` names no known variant, or the same variant as `base` (an override
        of an existing config's other keys keeps that config's settings).
        """
        variant = given.get("variant")
        if not isinstance(variant, str) or variant not in _VARIANT_PRESETS:
            return {}
        if base is not None and base.variant == variant:
            return {}
        return {k: v for k, v in _VARIANT_PRESETS[variant].items() if k not in given}


def _check_positive_int(name: str, value: Any) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"AgentConfig.{name} must be a positive int, got {value!r}.")


def _check_consistency(cfg: AgentConfig) -> None:
    if not 0.0 <= cfg.forget_fraction < 1.0:
        raise ValueError(
            f"AgentConfig.forget_fraction={cfg.forget_fraction} must lie in [0, 1) "
            "(it is the fraction p of nodes forgotten, e.g. 0.2).")
    if not 0.0 <= cfg.dropout < 1.0:
        raise ValueError(f"AgentConfig.dropout={cfg.dropout} must lie in [0, 1).")
    if cfg.capacity < 2:
        raise ValueError(f"AgentConfig.capacity={cfg.capacity} must be >= 2 (the memory needs a "
                         "node to replace when full).")
    if not -1.0 <= cfg.similarity_threshold <= 1.0:
        raise ValueError(f"AgentConfig.similarity_threshold={cfg.similarity_threshold} must be a "
                         "cosine similarity in [-1, 1].")
    if not cfg.vis_blocks or min(cfg.vis_blocks) < 1:
        raise ValueError(f"AgentConfig.vis_blocks={cfg.vis_blocks} must be a non-empty tuple of "
                         "block counts >= 1, e.g. (2, 2, 2, 2).")
    if cfg.embed_dim % 2:
        raise ValueError(f"AgentConfig.embed_dim={cfg.embed_dim} must be even (sinusoidal time "
                         "encoding).")
    if cfg.embed_dim % cfg.heads:
        raise ValueError(
            f"AgentConfig.embed_dim={cfg.embed_dim} must be divisible by heads={cfg.heads} "
            "(the decoders split D over the heads).")
    if cfg.train_forgetting and not cfg.forgetting:
        raise ValueError("AgentConfig.train_forgetting=True needs forgetting=True.")
    if not cfg.ltm_in_wm and cfg.ltm == "none":
        raise ValueError("AgentConfig.ltm_in_wm=False (LTM excluded from the WM) needs an LTM; "
                         "set ltm to 'embedding' or 'recurrent'.")
    if cfg.variant == "vgm" and cfg.ltm != "none":
        raise ValueError("agent.variant='vgm' has no global node: drop agent.ltm (the preset sets "
                         "'none') or use agent.variant='memonav' for a GCN graph with an LTM.")
    if cfg.variant == "cnnlstm" and cfg.forgetting:
        raise ValueError("agent.variant='cnnlstm' has no map to forget from: drop agent.forgetting "
                         "(the preset sets false).")
    if cfg.variant == "cnnlstm" and cfg.goal_match:
        raise ValueError("agent.goal_match=true needs a map (its inputs are node-to-goal similarities): "
                         "use agent.variant='memonav' or 'vgm', or drop agent.goal_match for cnnlstm.")
    if cfg.variant == "cnnlstm" and cfg.goal_in_fusion:
        raise ValueError("agent.goal_in_fusion=true is for the map-based variants (the CNN-LSTM's input already "
                         "holds e_goal): use agent.variant='memonav' or 'vgm', or drop agent.goal_in_fusion.")
    if cfg.variant == "cnnlstm" and cfg.direction_input:
        raise ValueError("agent.direction_input=true is for the map-based variants (it adds policy-fusion inputs): "
                         "use agent.variant='memonav' or 'vgm', or drop agent.direction_input.")
    if cfg.direction_near and not cfg.direction_input:
        raise ValueError("agent.direction_near=true reads the near logit of the direction head that "
                         "agent.direction_input keeps: set agent.direction_input=true too, or drop agent.direction_near.")


_VARIANT_PRESETS: dict[str, dict[str, Any]] = {
    "memonav": dict(variant="memonav", graph="gatv2", ltm="embedding", forgetting=True),
    "vgm": dict(variant="vgm", graph="gcn", ltm="none", forgetting=False),
    "cnnlstm": dict(variant="cnnlstm", graph="gcn", ltm="none", forgetting=False),
}

# Component ablation (paper Table 3: Forget / LTM / WM=GATv2) and LTM ablation (Table 4).
_ABLATION_PRESETS: dict[str, dict[str, Any]] = {
    "full": dict(),                                                          # T3 row 6, T4 row 1
    "no_forgetting": dict(forgetting=False),                                 # T3 row 5
    "no_ltm": dict(ltm="none"),                                              # GATv2 + forgetting
    "gcn_wm": dict(graph="gcn"),                                             # T3 row 4
    "gcn_ltm": dict(graph="gcn", forgetting=False),                          # T3 row 3
    "gcn_forgetting": dict(graph="gcn", ltm="none"),                         # T3 row 2
    "baseline_vgm": dict(graph="gcn", ltm="none", forgetting=False),         # T3 row 1
    "ltm_excluded": dict(ltm_in_wm=False),                                   # T4 row 2
    "random_node": dict(ltm="random_node"),                                  # T4 row 3
    "mean_stm": dict(ltm="mean_stm"),                                        # T4 row 4
    "recurrent_ltm": dict(ltm="recurrent"),                                  # the "respawn" LTM
}

ABLATIONS = tuple(_ABLATION_PRESETS)


def variant_config(name: str, **overrides: Any) -> AgentConfig:
    """The preset of agent `name` ("memonav" | "vgm" | "cnnlstm"), with fields overridden."""
    if name not in _VARIANT_PRESETS:
        raise ValueError(f"unknown agent variant {name!r}; use one of {', '.join(VARIANTS)}.")
    return AgentConfig(**{**_VARIANT_PRESETS[name], **overrides})


def ablation_config(name: str, **overrides: Any) -> AgentConfig:
    """MemoNav with one of the paper's ablations applied (names in `ABLATIONS`).

    full: MemoNav; no_forgetting; no_ltm; gcn_wm (WM by GCN, with LTM and forgetting);
    gcn_ltm; gcn_forgetting; baseline_vgm (Table 3 rows 6..1); ltm_excluded; random_node;
    mean_stm (Table 4 rows 2..4); recurrent_ltm (the reference code's "respawn" global node).
    """
    if name not in _ABLATION_PRESETS:
        raise ValueError(f"Unknown ablation {name!r}; use one of {', '.join(ABLATIONS)}.")
    return variant_config("memonav", **{**_ABLATION_PRESETS[name], **overrides})
