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

Stage = Literal["pretrain", "bc", "dagger", "ppo"]
EpisodeKind = Literal["1goal_easy", "1goal_medium", "1goal_hard", "1goal_random", "2goal", "3goal", "4goal", "imitation"]


def _positive(section: str, obj, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if value <= 0:
            raise ValueError(f"{section}.{name} must be positive, got {value}")


def _non_negative(section: str, obj, *names: str) -> None:
    for name in names:
        if getattr(obj, name) < 0:
            raise ValueError(f"{section}.{name} must be >= 0, got {getattr(obj, name)}")


def _check_dropout_rate(section: str, rate: float) -> None:
    if not 0 <= rate < 1:
        raise ValueError(f"{section}.prev_action_dropout must be a probability in [0, 1), got {rate} "
                         f"(1 would hide every previous action: drop the input instead)")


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
        configlib.check_choices(self, "scenes")
        _positive("scenes", self, "train_count", "val_count", "num_boxes", "room_size")
        if self.source == "mjcf" and not self.paths:
            raise ValueError("scenes.source=mjcf needs scenes.paths: .xml files or directories, "
                             "e.g. scenes.paths=[my_scenes/]")
        if self.source != "mjcf" and (self.paths or self.start is not None):
            raise ValueError(f"scenes.paths and scenes.start are read only with scenes.source=mjcf "
                             f"(source is {self.source!r})")


@dataclasses.dataclass(frozen=True)
class PoolConfig:
    """Training episode pools: `size` episodes of `kind` (PPO) or `imitation_kind` (BC, DAgger),
    resampled every `refresh_every` updates."""

    kind: EpisodeKind = "1goal_hard"
    imitation_kind: EpisodeKind = "imitation"
    size: int = 2048
    refresh_every: int = 50

    def __post_init__(self):
        configlib.check_choices(self, "pool")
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
class VisPretrainConfig:
    """F_vis pretraining on the goal's direction before BC (`train/direction.py`; beyond the paper).

    steps: updates, each on `batch` fresh random reachable poses (0 = off); lr: Adam's rate;
    head_width: the width of the two hidden layers of the head that is dropped afterwards.
    near_coef: weight of a second target, whether the goal is within env.success_distance (binary
    cross-entropy; 0 = off); near_share: the share of each batch's poses drawn there (the class
    is rare among uniform poses).
    """

    steps: int = 0
    batch: int = 256
    lr: float = 3e-3
    head_width: int = 64
    near_coef: float = 0.0
    near_share: float = 0.0

    def __post_init__(self):
        _non_negative("vis_pretrain", self, "steps", "near_coef")
        _positive("vis_pretrain", self, "batch", "lr", "head_width")
        if not 0.0 <= self.near_share <= 1.0:
            raise ValueError(f"vis_pretrain.near_share must lie in [0, 1], got {self.near_share}")


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning from the shortest-path expert, teacher-forced clips (REFERENCE §10.2).

    random_phase: the expert streams start at random phases, so clips start anywhere in an
    episode (memory and time index reset at the clip start).  stop_weight: loss weight of STOP
    labels (the other classes weigh 1).  stop_calibrated: the weighted CE is taken on the logits
    plus log(stop_weight) at STOP, so the weight strengthens STOP's gradient without inflating the
    policy's own P(STOP) (a weighted CE alone learns P(STOP) × stop_weight, renormalised; logit
    adjustment, Menon et al. 2021).  goal_yaw_augment: roll every goal panorama's columns by a
    fresh random shift each update (a free 360° rotation; the policy is not rotation invariant).
    bearing_coef: weight of the bearing auxiliary loss (needs agent.bearing_head; 0 = off).
    vis_lr_scale: F_vis's learning rate as a share of lr (0 freezes F_vis, keeping what
    vis_pretrain taught it; at the full rate BC's first updates erase it: docs/RESULTS.md).
    prev_action_dropout: share of the steps at which the policy is fed NO_ACTION instead of the
    previous action (as at an episode start), so it cannot learn to copy the expert's last action
    (0 = the reference's teacher forcing).
    """

    updates: int = 2000
    num_envs: int = 256
    clip_len: int = 100
    lr: float = 1e-4
    max_grad_norm: float = 1.0
    aux_coef: float = 1.0
    stop_weight: float = 1.0
    stop_calibrated: bool = False
    random_phase: bool = True
    goal_yaw_augment: bool = True
    bearing_coef: float = 0.0
    vis_lr_scale: float = 1.0
    prev_action_dropout: float = 0.0

    def __post_init__(self):
        _positive("bc", self, "stop_weight", "updates", "num_envs", "clip_len", "lr", "max_grad_norm")
        _non_negative("bc", self, "bearing_coef", "vis_lr_scale")
        _check_dropout_rate("bc", self.prev_action_dropout)


@dataclasses.dataclass(frozen=True)
class DAggerConfig:
    """On-policy imitation (train/dagger.py): the learner acts, the in-env expert labels each state.

    beta_start → beta_end: probability of executing the expert's action, linear over beta_updates.
    wrong_stop: a learner STOP the expert would not make executes the expert's action ("expert")
    or ends the episode ("end").  noise: actuation noise on while acting, as at evaluation.
    value_coef, gamma, gae_lambda: the critic is fitted to these rollouts' GAE returns.
    stop_weight, stop_calibrated: as in `BCConfig`.
    goal_yaw_augment: each pool round's goal panoramas rolled by a random column shift per goal.
    bearing_coef, vis_lr_scale, prev_action_dropout: as in `BCConfig`.
    rehearsal_envs: expert streams (`BCConfig`'s random-phase clips, `rollout_len` steps) replayed
    beside each rollout, whose BC loss (this section's loss settings) is added with weight
    rehearsal_coef, so on-policy updates do not undo what BC learnt on the expert's paths (0: off).
    """

    updates: int = 500
    num_envs: int = 256
    rollout_len: int = 64
    lr: float = 1e-4
    max_grad_norm: float = 1.0
    aux_coef: float = 1.0
    stop_weight: float = 1.0
    stop_calibrated: bool = False
    value_coef: float = 0.5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    beta_start: float = 0.5
    beta_end: float = 0.0
    beta_updates: int = 250
    wrong_stop: Literal["expert", "end"] = "expert"
    noise: bool = True
    goal_yaw_augment: bool = True
    remat: bool = True
    bearing_coef: float = 0.0
    vis_lr_scale: float = 1.0
    prev_action_dropout: float = 0.0
    rehearsal_envs: int = 0
    rehearsal_coef: float = 1.0

    def __post_init__(self):
        configlib.check_choices(self, "dagger")
        _positive("dagger", self, "updates", "num_envs", "rollout_len", "lr", "max_grad_norm", "stop_weight")
        _non_negative("dagger", self, "bearing_coef", "vis_lr_scale", "rehearsal_envs", "rehearsal_coef")
        _check_dropout_rate("dagger", self.prev_action_dropout)
        for name in ("beta_start", "beta_end"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"dagger.{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if self.beta_updates < 0:
            raise ValueError(f"dagger.beta_updates must be >= 0, got {self.beta_updates}")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError("dagger.gamma must be in (0, 1] and dagger.gae_lambda in [0, 1]")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Recurrent PPO (REFERENCE §10.3, with more envs and shorter segments).

    noise: actuation noise on while acting.  value_warmup_updates: the first updates train the
    critic head alone.  value_clip: the value loss's clip range in the returns' units (0 = none).
    expert_coef: weight of a CE term against the in-env expert's labels, decayed linearly to 0
    over expert_decay_updates (0 = constant).  stop_coef: weight of a binary cross-entropy between
    the policy's P(STOP) and whether the in-env expert says STOP at the visited state (constant; it
    anchors STOP to the goal's distance while the other actions are left to the RL terms).
    goal_yaw_augment: roll every goal panorama's columns
    by a fresh random shift per pool round, as DAgger does (a free 360° rotation).
    vis_lr_scale: as in `BCConfig`.
    """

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
    noise: bool = True
    value_warmup_updates: int = 0
    value_clip: float = 1.0
    expert_coef: float = 0.0
    expert_decay_updates: int = 0
    stop_coef: float = 0.0
    goal_yaw_augment: bool = True
    vis_lr_scale: float = 1.0

    @property
    def needs_expert_labels(self) -> bool:
        return self.expert_coef > 0 or self.stop_coef > 0

    def __post_init__(self):
        for name in ("value_warmup_updates", "value_clip", "expert_coef", "expert_decay_updates", "stop_coef",
                     "vis_lr_scale"):
            if getattr(self, name) < 0:
                raise ValueError(f"ppo.{name} must be >= 0, got {getattr(self, name)}")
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
    kind: EpisodeKind = "1goal_hard"
    greedy: bool = False

    def __post_init__(self):
        configlib.check_choices(self, "eval")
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
    compile_ahead: bool = True  # compile the later stages' updates on host threads while earlier ones run
    # a run directory whose pretrained F_loc and F_vis (its encoders.msgpack) this run starts from instead
    # of pretraining them; refused unless that run's config equals this one but for the model's keys
    encoders_from: str = ""

    def __post_init__(self):
        _positive("run", self, "log_every", "checkpoint_every", "keep_checkpoints")
        if self.time_limit_s < 0:
            raise ValueError(f"run.time_limit_s must be >= 0 (0 = no limit), got {self.time_limit_s}")
        if self.devices < 0:
            raise ValueError(f"run.devices must be >= 0 (0 = all), got {self.devices}")
        if not self.stages:
            raise ValueError("run.stages must name at least one of pretrain, bc, dagger, ppo")


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything one `python -m memonav_jax.train` run needs."""

    env: EnvConfig = EnvConfig()
    scenes: ScenesConfig = ScenesConfig()
    pool: PoolConfig = PoolConfig()
    agent: AgentConfig = AgentConfig()
    pretrain: PretrainConfig = PretrainConfig()
    vis_pretrain: VisPretrainConfig = VisPretrainConfig()
    bc: BCConfig = BCConfig()
    dagger: DAggerConfig = DAggerConfig()
    ppo: PPOConfig = PPOConfig()
    eval: EvalConfig = EvalConfig()
    run: RunConfig = RunConfig()

    def __post_init__(self):
        for stage in ("bc", "dagger"):
            if getattr(self, stage).bearing_coef > 0 and not self.agent.bearing_head:
                raise ValueError(f"{stage}.bearing_coef > 0 trains the bearing head: set agent.bearing_head=true "
                                 f"(or {stage}.bearing_coef=0)")
        if self.agent.direction_input:
            self._check_direction_input()

    def _check_direction_input(self):
        if not self.vis_pretrain.steps and not self.run.encoders_from:
            raise ValueError("agent.direction_input=true reads the head that F_vis's direction pretraining fits: "
                             "set vis_pretrain.steps > 0 (or run.encoders_from a run that did), or drop "
                             "agent.direction_input")
        if self.agent.direction_width != self.vis_pretrain.head_width:
            raise ValueError(f"agent.direction_width ({self.agent.direction_width}) is the width of the head that "
                             f"vis_pretrain fits: set it equal to vis_pretrain.head_width ({self.vis_pretrain.head_width})")
        if self.agent.direction_near and not self.vis_pretrain.near_coef > 0:
            raise ValueError("agent.direction_near=true reads the head's near logit, which vis_pretrain fits only "
                             "with vis_pretrain.near_coef > 0 (and vis_pretrain.near_share > 0 to draw near views): "
                             "set them, or drop agent.direction_near")


# keys a run may change when resumed, and that are not part of what it trains (its recipe)
BOOKKEEPING_KEYS = frozenset({"run.log_every", "run.checkpoint_every", "run.time_limit_s", "run.compile_ahead",
                              "eval.every", "run.encoders_from"})


def stage_lengths(cfg: Config) -> dict[str, int]:
    """{stage: its steps or updates} for every stage, run or not."""
    return {"pretrain": cfg.pretrain.steps, "bc": cfg.bc.updates, "dagger": cfg.dagger.updates, "ppo": cfg.ppo.updates}


def env_steps_per_update(cfg: Config, stage: str) -> int | None:
    """Env-steps one update of `stage` takes (envs × steps per env, DAgger's rehearsal streams
    included), None for a stage without envs."""
    section = getattr(cfg, stage, None)
    num_envs = getattr(section, "num_envs", None)
    num_envs = num_envs and num_envs + getattr(section, "rehearsal_envs", 0)
    steps = getattr(section, "clip_len", None) or getattr(section, "rollout_len", None)
    return num_envs * steps if num_envs and steps else None


def load_config(path: str | None = None, overrides: tuple[str, ...] | list[str] = ()) -> Config:
    """The config from a YAML file (or the defaults when `path` is None) with dotted overrides.

    Defaults, then the preset of the named `agent.variant`, then every key the file or an
    override gives.  Raises `configlib.ConfigError` naming the offending key on any invalid input.
    """
    if path:
        return configlib.load_yaml(Config, path, list(overrides))
    return configlib.build(Config, {}, list(overrides))
