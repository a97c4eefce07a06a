"""The agent as one unit: F_loc, F_vis, the network and the memory update behind init / encode / step.

`Agent(cfg)` is a facade over the existing pure functions (`policy.init_params`,
`policy.agent_step`, `MemoNavNet.encode`, the F_loc `LocalizationEncoder`).  Its variables are
one tree {"policy": the network's {'params', 'batch_stats'}, "loc": F_loc's variables}, the tree
an export's params.npz holds.  Training keeps the two apart (F_loc is pretrained, then frozen:
`TrainState.variables` and `TrainState.loc_variables`, saved so in checkpoints), so there the
tree is composed as {"policy": state.variables, "loc": state.loc_variables}.

    agent = Agent(cfg)
    variables = agent.init(key, obs)                   # obs: an ImageObservation of example panoramas
    state = agent.initial_state(batch)
    out, state = agent.step(variables, state, obs, episode_start, goal_changed, key)
    state = state.replace(prev_action=action)          # the action executed
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from memonav_jax.agent import policy
from memonav_jax.agent.agent_config import AgentConfig
from memonav_jax.agent.encoders import LocalizationEncoder
from memonav_jax.agent.observation import EmbeddedObservation, ImageObservation, Observation, Panorama, check_kind


@dataclasses.dataclass(frozen=True)
class Agent:
    """The MemoNav / VGM / CNN-LSTM agent of `cfg` (static, hashable: usable as a jit static arg)."""

    cfg: AgentConfig

    @property
    def loc_net(self) -> LocalizationEncoder:
        """F_loc, the localisation encoder (frozen inside the agent)."""
        cfg = self.cfg
        return LocalizationEncoder(base_width=cfg.loc_base_width, out_dim=cfg.embed_dim,
                                   dtype=policy.compute_dtype(cfg))

    def init(self, key, obs: ImageObservation) -> dict:
        """Fresh variables {"policy", "loc"} for panoramas of the shape of obs.current (B, H, W, ...).

        key is split in two: (policy key → `policy.init_params`, loc key → F_loc's init).
        """
        k_policy, k_loc = jax.random.split(key)
        height, width = obs.current.rgb.shape[1:3]
        return {"policy": policy.init_params(self.cfg, k_policy, (height, width)),
                "loc": self.loc_net.init(k_loc, obs.current.rgb, obs.current.depth)}

    def initial_state(self, batch: int) -> policy.AgentState:
        """The AgentState (B = batch) before any step (`policy.initial_agent_state`)."""
        return policy.initial_agent_state(self.cfg, batch)

    def localise(self, variables: dict, panorama: Panorama) -> jnp.ndarray:
        """(B, D) F_loc embeddings of panoramas (B, H, W, ...), without gradient (F_loc is frozen)."""
        return jax.lax.stop_gradient(self.loc_net.apply(variables["loc"], panorama.rgb, panorama.depth))

    def encode(self, variables: dict, obs: Observation) -> EmbeddedObservation:
        """F_vis of obs's panoramas as the step computes them (`MemoNavNet.encode`): -> embedding,
        goal_embedding (B, D); goal_loc kept, or with goal_match F_loc of obs.goal where obs lacks it."""
        check_kind(obs)
        obs = self.with_goal_loc(variables, obs)
        e_cur, e_goal = policy.MemoNavNet(self.cfg).apply(variables["policy"], obs, method=policy.MemoNavNet.encode)
        return EmbeddedObservation(embedding=e_cur, goal_embedding=e_goal, goal_loc=obs.goal_loc)

    def with_goal_loc(self, variables: dict, obs: Observation) -> Observation:
        """obs with goal_loc = F_loc(obs.goal) (B, D) where goal_match needs it and an
        ImageObservation lacks it; else obs unchanged (validation names a missing goal_loc)."""
        if not self.cfg.goal_match or obs.goal_loc is not None or not isinstance(obs, ImageObservation):
            return obs
        return obs.replace(goal_loc=self.localise(variables, obs.goal))

    def step(self, variables: dict, state: policy.AgentState, obs: Observation, episode_start, goal_changed, key,
             train: bool = False, forgetting: bool | None = None, loc=None, forget_fraction=None):
        """One agent step (`policy.agent_step`): memory update, network, forgetting.

        obs: any `Observation` of B envs; episode_start, goal_changed (B,) bool; key: PRNG key;
        train, forgetting, forget_fraction as `policy.agent_step`.  loc: (B, D) F_loc embeddings of the current
        panoramas; None → F_loc of obs.current (an EmbeddedObservation needs loc given: the
        memory is built from it).  With
        goal_match, goal_loc comes from obs or from F_loc of an ImageObservation's goal.
        Returns (PolicyOutput, AgentState); set the executed action with state.replace(prev_action=...).
        """
        check_kind(obs)
        if loc is None and self.cfg.has_map and not isinstance(obs, EmbeddedObservation):
            loc = self.localise(variables, obs.current)
        obs = self.with_goal_loc(variables, obs)
        return policy.agent_step(variables["policy"], state, obs, loc, episode_start, goal_changed, self.cfg, key,
                                 train=train, forgetting=forgetting, forget_fraction=forget_fraction)
