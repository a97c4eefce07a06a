"""The top-level training configuration: one frozen dataclass per concern, composed in `Config`.

Component settings live with their components (`EnvConfig` in env/navenv.py, `AgentConfig` in
agent/agent_config.py, ...); this module only composes them and adds the training stages.
Load with `load_config(path, overrides)`; the strict loading rules (unknown keys, types, "did you
mean") are in `memonav_jax.configlib`.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from memonav_jax import configlib
from memonav_jax.agent.agent_config import AgentConfig
from memonav_jax.env.navenv import EnvConfig

Stage = Literal["pretrain", "bc", "ppo"]


def _positive(section: str, obj, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if value <= 0:
            raise ValueError(f"{section}.{name} must be positive, got {value}")


@dataclasses.dataclass(frozen=True)
class ScenesConfig:
    """Where scenes come from. `procedural`: generated houses by split; `room`: one walled room
    (`room_size` metres square) for smoke tests and the trivial learning check; `mjcf`: the
    user's MJCF files in `paths` (.xml files or directories of them; every split uses all of
    them), navigated in the region holding `start` (x, y in the files' coordinates) if given,
    else in the largest region enclosed by their walls (env/scenes/mjcf.py)."""

    source: Literal["procedural", "room", "mjcf"] = "procedural"
    train_count: int = 200
    val_count: int = 20
    num_boxes: int = 64
    room_size: float = 4.0
    paths: tuple[str, ...] = ()
    start: tuple[float, float] | None = None

    def __post_init__(self):
        _positive("scenes", self, "train_count", "val_count", "num_boxes", "room_size")
        if self.source == "mjcf" and not self.paths:
            raise ValueError("scenes.source=mjcf needs scenes.paths: .xml files or directories, "
                             "e.g. scenes.paths=[my_scenes/]")
        if self.source != "mjcf" and (self.paths or self.start is not None):
            raise ValueError(f"scenes.paths and scenes.start are read only with scenes.source=mjcf "
                             f"(source is {self.source!r})")


@dataclasses.dataclass(frozen=True)
class PoolConfig:
    """Training episode pools: `size` episodes of `kind`, resampled every `refresh_every` updates."""

    kind: str = "1goal_hard"
    size: int = 2048
    refresh_every: int = 50

    def __post_init__(self):
        _positive("pool", self, "size", "refresh_every")


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Contrastive pretraining of the frozen localisation encoder F_loc."""

    steps: int = 2000
    batch: int = 128
    lr: float = 3e-4
    temperature: float = 0.1
    max_offset: float = 0.3
    eval_every: int = 500
    eval_queries: int = 256

    def __post_init__(self):
        _positive("pretrain", self, "steps", "batch", "lr", "temperature", "eval_every", "eval_queries")


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning from the shortest-path expert, teacher-forced clips (REFERENCE §10.2)."""

    updates: int = 2000
    num_envs: int = 256
    clip_len: int = 100
    lr: float = 1e-4
    max_grad_norm: float = 1.0
    aux_coef: float = 1.0

    def __post_init__(self):
        _positive("bc", self, "updates", "num_envs", "clip_len", "lr", "max_grad_norm")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Recurrent PPO (REFERENCE §10.3, with more envs and shorter segments)."""

    updates: int = 1000
    num_envs: int = 1024
    rollout_len: int = 64
    epochs: int = 2
    minibatches: int = 8
    lr: float = 2.5e-5
    adam_eps: float = 1e-5
    clip: float = 0.2
    gamma: float = 0.99
    gae_lambda: float = 0.95
    value_coef: float = 0.5
    entropy_coef: float = 0.01
    aux_coef: float = 1.0
    max_grad_norm: float = 0.2
    remat: bool = True

    def __post_init__(self):
        _positive("ppo", self, "updates", "num_envs", "rollout_len", "epochs", "minibatches", "lr", "max_grad_norm")
        if self.num_envs % self.minibatches:
            raise ValueError(f"ppo.num_envs ({self.num_envs}) must be divisible by ppo.minibatches ({self.minibatches})")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError("ppo.gamma must be in (0, 1] and ppo.gae_lambda in [0, 1]")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Periodic validation during training."""

    every: int = 100  # updates between validations, and at each stage's end; 0 = never
    episodes: int = 128
    kind: str = "1goal_hard"
    greedy: bool = False

    def __post_init__(self):
        _positive("eval", self, "episodes")
        if self.every < 0:
            raise ValueError(f"eval.every must be >= 0 (0 = no validation during training), got {self.every}")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Seed, stages and bookkeeping of one training run."""

    seed: int = 0
    stages: tuple[Stage, ...] = ("pretrain", "bc", "ppo")
    log_every: int = 10
    checkpoint_every: int = 100
    keep_checkpoints: int = 3
    devices: int = 0  # 0 = all visible devices
    time_limit_s: float = 0.0  # > 0: checkpoint and stop after this many seconds (continue with --resume)

    def __post_init__(self):
        _positive("run", self, "log_every", "checkpoint_every", "keep_checkpoints")
        if self.time_limit_s < 0:
            raise ValueError(f"run.time_limit_s must be >= 0 (0 = no limit), got {self.time_limit_s}")
        if self.devices < 0:
            raise ValueError(f"run.devices must be >= 0 (0 = all), got {self.devices}")
        if not self.stages:
            raise ValueError("run.stages must name at least one of pretrain, bc, ppo")


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything one `python -m memonav_jax.train` run needs."""

    env: EnvConfig = EnvConfig()
    scenes: ScenesConfig = ScenesConfig()
    pool: PoolConfig = PoolConfig()
    agent: AgentConfig = AgentConfig()
    pretrain: PretrainConfig = PretrainConfig()
    bc: BCConfig = BCConfig()
    ppo: PPOConfig = PPOConfig()
    eval: EvalConfig = EvalConfig()
    run: RunConfig = RunConfig()


def load_config(path: str | None = None, overrides: tuple[str, ...] | list[str] = ()) -> Config:
    """The config from a YAML file (or the defaults when `path` is None) with dotted overrides.

    Raises `configlib.ConfigError` naming the offending key on any invalid input.
    """
    cfg = configlib.load_yaml(Config, path) if path else Config()
    return configlib.apply_overrides(cfg, list(overrides))
