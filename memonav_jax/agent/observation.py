"""What the agent observes per step, as typed pytrees: the kind of observation picks the F_vis path.

Three kinds, all with a leading batch axis B (add T in front for a stored segment):

* `ImageObservation`: the current and the goal panorama; F_vis encodes both (one batch of 2B).
* `CachedGoalObservation`: the current panorama and the goal's F_vis embedding, read from a table
  (`acting.goal_cache`: a rollout's goal embeddings are fixed for an update).
* `EmbeddedObservation`: both F_vis embeddings, computed outside the step (training replays batch
  F_vis over time; `Agent.encode`).

Each carries `goal_loc` (B, D), the F_loc embedding of the goal panorama that `agent.goal_match`
reads (None otherwise: it is then an empty pytree node, so scans and vmaps pass it through).
`validate(cfg, batch)` holds the shape and dtype checks, its errors naming the field.  The env's
and the exported policy's observation dict (rgb, depth, goal_rgb, goal_depth) becomes an
`ImageObservation` at that boundary only (`ImageObservation.from_dict`).
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
from flax import struct

from memonav_jax.agent.agent_config import AgentConfig


@struct.dataclass
class Panorama:
    """One RGB-D panorama per env: rgb (B, H, W, 3) uint8, depth (B, H, W, 1) float32 in [0, 1]."""

    rgb: jnp.ndarray
    depth: jnp.ndarray

    def validate(self, batch: int, name: str = "obs.current", like: Panorama | None = None) -> None:
        """Checks shapes and dtypes; `like`: another panorama whose shape this one must have."""
        rgb_shape, rgb_dtype = _shape(self.rgb), _dtype(self.rgb)
        if like is not None and rgb_shape != _shape(like.rgb):
            raise ValueError(f"{name}.rgb must have the shape {_shape(like.rgb)} of the current panorama's rgb, "
                             f"got {_described(self.rgb)}.")
        if rgb_shape is None or len(rgb_shape) != 4 or rgb_shape[0] != batch or rgb_shape[-1] != 3 \
                or rgb_dtype != jnp.uint8:
            raise ValueError(f"{name}.rgb must be (B={batch}, H, W, 3) uint8, got {_described(self.rgb)}.")
        want = rgb_shape[:3] + (1,)
        if _shape(self.depth) != want or _dtype(self.depth) != jnp.float32:
            raise ValueError(f"{name}.depth must be float32 {want} to match {name}.rgb, got "
                             f"{_described(self.depth)}.")


@struct.dataclass
class ImageObservation:
    """Current and goal panoramas (`Panorama`, both (B, H, W, ...)); goal_loc (B, D) or None."""

    current: Panorama
    goal: Panorama
    goal_loc: jnp.ndarray | None = None

    @staticmethod
    def from_dict(obs: Mapping) -> ImageObservation:
        """From the env's / the export's dict: rgb, depth, goal_rgb, goal_depth (other keys ignored)."""
        return ImageObservation(current=Panorama(rgb=obs["rgb"], depth=obs["depth"]),
                                goal=Panorama(rgb=obs["goal_rgb"], depth=obs["goal_depth"]))

    def with_goal_embedding(self, goal_embedding: jnp.ndarray) -> CachedGoalObservation:
        """This observation with the goal panorama replaced by its F_vis embedding (B, D)."""
        return CachedGoalObservation(current=self.current, goal_embedding=goal_embedding, goal_loc=self.goal_loc)

    def validate(self, cfg: AgentConfig, batch: int) -> None:
        """Raises ValueError naming the first field of the wrong shape or dtype."""
        self.current.validate(batch)
        self.goal.validate(batch, "obs.goal", like=self.current)
        _check_goal_loc(self.goal_loc, cfg, batch)


@struct.dataclass
class CachedGoalObservation:
    """The current panorama (`Panorama`, (B, H, W, ...)), the goal's F_vis embedding goal_embedding
    (B, D) float32, goal_loc (B, D) or None."""

    current: Panorama
    goal_embedding: jnp.ndarray
    goal_loc: jnp.ndarray | None = None

    def validate(self, cfg: AgentConfig, batch: int) -> None:
        """Raises ValueError naming the first field of the wrong shape or dtype."""
        self.current.validate(batch)
        _check_embedding(self.goal_embedding, "obs.goal_embedding", cfg, batch)
        _check_goal_loc(self.goal_loc, cfg, batch)


@struct.dataclass
class EmbeddedObservation:
    """F_vis embeddings of the current panorama, embedding (B, D), and of the goal, goal_embedding
    (B, D), both float32; goal_loc (B, D) or None."""

    embedding: jnp.ndarray
    goal_embedding: jnp.ndarray
    goal_loc: jnp.ndarray | None = None

    def validate(self, cfg: AgentConfig, batch: int) -> None:
        """Raises ValueError naming the first field of the wrong shape."""
        _check_embedding(self.embedding, "obs.embedding", cfg, batch)
        _check_embedding(self.goal_embedding, "obs.goal_embedding", cfg, batch)
        _check_goal_loc(self.goal_loc, cfg, batch)


Observation = ImageObservation | CachedGoalObservation | EmbeddedObservation
OBSERVATION_TYPES = (ImageObservation, CachedGoalObservation, EmbeddedObservation)


def validate(obs, cfg: AgentConfig, batch: int) -> None:
    """Checks that obs is one of the `Observation` kinds and that its fields fit (B = batch)."""
    check_kind(obs)
    obs.validate(cfg, batch)


def check_kind(obs) -> None:
    """Raises TypeError unless obs is one of the `Observation` kinds."""
    if not isinstance(obs, OBSERVATION_TYPES):
        names = ", ".join(t.__name__ for t in OBSERVATION_TYPES)
        raise TypeError(f"obs must be one of {names} (memonav_jax.agent.observation), got "
                        f"{type(obs).__name__}; an env observation dict converts with "
                        "ImageObservation.from_dict(obs).")


def _check_embedding(x, name: str, cfg: AgentConfig, batch: int) -> None:
    want = (batch, cfg.embed_dim)
    if _shape(x) != want:
        raise ValueError(f"{name} must be the (B, D) = {want} F_vis embeddings, got {_described(x)}.")


def _check_goal_loc(goal_loc, cfg: AgentConfig, batch: int) -> None:
    want = (batch, cfg.embed_dim)
    if cfg.goal_match and _shape(goal_loc) != want:
        raise ValueError(f"agent.goal_match=true needs obs.goal_loc, the (B, D) = {want} F_loc embeddings of the "
                         f"goal panoramas (`Agent.encode`, `Actor.localise` of obs.goal), got {_described(goal_loc)}.")


def _shape(x) -> tuple | None:
    return None if x is None else tuple(jnp.shape(x))


def _dtype(x):
    return None if x is None else jnp.result_type(x)


def _described(x) -> str:
    return "nothing" if x is None else f"{_dtype(x)} {_shape(x)}"
