"""The training job: runs the stages a config names (pretrain → bc → dagger → ppo) with checkpoints.

Each stage is a host loop over one jitted update function; the loop only logs, evaluates,
refreshes episode pools and checkpoints.  Checkpoint steps are global: a stage's updates are
numbered after all updates of the stages before it, so a resumed run finds its place from the
latest checkpoint's metadata alone.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from memonav_jax import configlib, parallel, world
from memonav_jax.acting import imitation
from memonav_jax.acting.actor import Actor
from memonav_jax.acting.replay import replay_mode
from memonav_jax.agent import policy
from memonav_jax.checkpoint import Checkpointer, CheckpointError
from memonav_jax.config import BOOKKEEPING_KEYS, Config, env_steps_per_update, stage_lengths
from memonav_jax.evaluate.batch import evaluate_pool
from memonav_jax.train import bc, dagger, direction, encoders, ppo, pretrain
from memonav_jax.train.ahead import AheadCompiler, safe_to_compile_ahead
from memonav_jax.train.logging import RunLogger, progress_bar, short_postfix
from memonav_jax.train.plan import plan_lines, scene_generation_note
from memonav_jax.train.state import TrainState, all_finite, new_train_state
from memonav_jax.train.stopping import Interrupted, StopSignals


class TrainingDiverged(RuntimeError):
    """A loss or parameter became NaN/inf; the last good checkpoint is left in place."""


class Preempted(Exception):
    """Raised internally when `stop_after` updates have run (simulated preemption)."""


LENGTH_KEYS = {"pretrain": "pretrain.steps", "bc": "bc.updates", "dagger": "dagger.updates", "ppo": "ppo.updates"}
POOL_PURPOSE = {"bc": 2, "ppo": 3, "dagger": 5}  # seeds the stages' pool rounds apart
POLICY_STAGES = ("bc", "dagger", "ppo")
STAGE_SECTIONS = {"pretrain": ("pretrain",), "bc": ("vis_pretrain", "bc"), "dagger": ("dagger",), "ppo": ("ppo",)}


def resume_changes(saved: dict, cfg: Config, stage: str) -> set[str]:
    """Dotted keys in which `cfg` changes the config a checkpoint was written with (`saved`, a nested
    dict) beyond what a run resumed inside `stage` may change.  `saved` is read at today's code, so a
    key added since the checkpoint takes its default and is no change; a saved config that no longer
    loads raises CheckpointError naming why."""
    try:
        saved = encoders.at_this_version(saved)
    except configlib.ConfigError as exc:
        raise CheckpointError(f"the checkpoint's config does not load at this version ({exc}); start a new "
                              "run directory") from None
    changed = configlib.changed_keys(saved, configlib.to_dict(cfg)) - resumable_keys(cfg, stage)
    added = appended_stages(saved["run"]["stages"], cfg.run.stages)
    if not added:
        return changed
    sections = {section for added_stage in added for section in STAGE_SECTIONS[added_stage]}
    return {key for key in changed if key != "run.stages" and key.split(".")[0] not in sections}


def resumable_keys(cfg: Config, stage: str) -> frozenset[str]:
    """Config keys a run resumed inside `stage` may change: the lengths of that stage and the
    later ones (earlier lengths fix the global step numbering), and logging/checkpoint cadence."""
    stages = list(cfg.run.stages)
    later = stages[stages.index(stage):] if stage in stages else []
    return BOOKKEEPING_KEYS | {LENGTH_KEYS[s] for s in later}


def appended_stages(saved_stages, stages) -> tuple[str, ...]:
    """The stages `stages` adds after the end of a checkpoint's `saved_stages` when those are its
    beginning (a finished BC run continued by `dagger` and `ppo`), else ().  A resumed run may add
    them, with any settings of their own config sections (`STAGE_SECTIONS`): nothing has run them yet."""
    saved_stages, stages = tuple(saved_stages), tuple(stages)
    if len(stages) <= len(saved_stages) or stages[:len(saved_stages)] != saved_stages:
        return ()
    return stages[len(saved_stages):]


class Job:
    """One run directory: config, scene banks, env, logger, checkpointer."""

    def __init__(self, cfg: Config, run_dir: str | Path, resume: bool = False, tensorboard: bool = True,
                 stop_after: int | None = None, quiet: bool = False):
        self.cfg = cfg
        self.updates_left = stop_after
        self.signals: StopSignals | None = None  # set by `run`: SIGINT / SIGTERM stop requests
        self.started = time.monotonic()
        self.run_dir = Path(run_dir)
        if resume and not self.run_dir.is_dir():
            raise CheckpointError(f"--resume: the run directory {self.run_dir} does not exist (nothing was "
                                  "created); give the --run-dir of an earlier run, or drop --resume to start one")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.checkpoints = Checkpointer(self.run_dir / "checkpoints", keep=cfg.run.keep_checkpoints)
        if not resume and self.checkpoints.latest_step() is not None:
            raise CheckpointError(f"{self.run_dir} already holds checkpoints of a run; continue it with "
                                  f"`python -m memonav_jax.train --run-dir {self.run_dir} --resume`, or choose "
                                  "another --run-dir (nothing was overwritten)")
        self.resume_meta = self._resume_meta() if resume else None
        self.shared_encoder_metrics: dict | None = None  # vis_pretrain's scores of `run.encoders_from`'s encoders
        configlib.save_yaml(cfg, self.run_dir / "config.yaml")
        self.env = world.make_env(cfg)
        try:
            self.mesh = parallel.make_mesh(cfg.run.devices)
            env_counts = (("bc.num_envs", cfg.bc.num_envs), ("dagger.num_envs", cfg.dagger.num_envs),
                          ("dagger.rehearsal_envs", cfg.dagger.rehearsal_envs), ("ppo.num_envs", cfg.ppo.num_envs))
            for key, num_envs in env_counts:
                if key.split(".")[0] in cfg.run.stages and num_envs:
                    parallel.check_divisible(num_envs, self.mesh, key)
        except ValueError as exc:
            raise configlib.ConfigError(str(exc)) from None
        self.actor = Actor(self.env, cfg.agent, mesh=self.mesh if self.mesh.size > 1 else None)
        self._noisy_actor = None
        if not quiet:
            self.announce()
        self.train_bank = world.scene_bank(cfg, "train")
        self.val_bank = world.scene_bank(cfg, "val")
        self.logger = RunLogger(self.run_dir, tensorboard=tensorboard,
                                resume_step=self.checkpoints.latest_step() if resume else None)
        self.offsets = self._stage_offsets()
        self.key = jax.random.PRNGKey(cfg.run.seed)
        self._val_params = None
        self._functions: dict[str, StageFunctions] = {}
        self._first_pools: dict[str, object] = {}
        self._pool_locks = {stage: threading.Lock() for stage in POOL_PURPOSE}
        self.ahead: AheadCompiler | None = None  # set by `run` when run.compile_ahead

    def actor_for(self, noise: bool) -> Actor:
        """The actor whose env has actuation noise on (`noise`) or as `env.motion.noise` says."""
        if not noise or self.cfg.env.motion.noise:
            return self.actor
        if self._noisy_actor is None:
            self._noisy_actor = Actor(world.make_env(self.cfg, noise=True), self.cfg.agent, mesh=self.actor.mesh)
        return self._noisy_actor

    def _resume_meta(self) -> dict | None:
        if self.checkpoints.latest_step() is None:
            raise CheckpointError(f"--resume given but {self.checkpoints.directory} holds no checkpoint")
        meta = self.checkpoints.read_meta()
        saved = meta.get("config")
        if saved is not None:
            changed = resume_changes(saved, self.cfg, meta["stage"])
            if changed:
                raise CheckpointError(
                    f"the checkpoint was written with another config ({', '.join(sorted(changed))} differ); resume "
                    f"with the run's own config ({self.run_dir / 'config.yaml'}) or start a new run directory "
                    "(a resumed run may change only the lengths of its current and later stages, add stages after "
                    "its last one with their own settings, and "
                    f"{', '.join(sorted(BOOKKEEPING_KEYS))})")
            length = stage_lengths(self.cfg)[meta["stage"]]
            if length < meta["stage_update"]:
                raise CheckpointError(f"the checkpoint is at {meta['stage']} update {meta['stage_update']}, past the "
                                      f"{length} updates this config gives that stage")
        return meta

    def announce(self) -> None:
        """Prints the start-up plan (devices, run dir, stages) and any scene generation to come."""
        devices = list(self.mesh.devices.flat)
        lines = plan_lines(self.cfg, self.run_dir, devices, stage_lengths(self.cfg), self.resume_meta)
        note = scene_generation_note(self.cfg)
        print("\n".join(lines + ([note] if note else [])), file=sys.stderr, flush=True)

    def _stage_offsets(self) -> dict[str, int]:
        lengths, offsets, total = stage_lengths(self.cfg), {}, 0
        for stage in self.cfg.run.stages:
            offsets[stage] = total
            total += lengths[stage]
        return offsets

    # -- bookkeeping shared by the stages ----------------------------------------------------
    def resume_for(self, stage: str):
        """The (tree-like → restored tree, stage update) to resume `stage` from, or None."""
        meta = self.resume_meta
        if meta is None or meta["stage"] != stage:
            return None
        return meta

    def skip(self, stage: str) -> bool:
        """True for stages that finished before the checkpoint we resume from, and for `pretrain`
        when the encoders come from another run (`run.encoders_from`)."""
        if stage == "pretrain" and self.cfg.run.encoders_from:
            return True
        if self.resume_meta is None:
            return False
        stages = list(self.cfg.run.stages)
        return stages.index(stage) < stages.index(self.resume_meta["stage"])

    def save(self, stage: str, update: int, tree, completed: bool = False, policy: dict | None = None) -> None:
        meta = {"stage": stage, "stage_update": int(update), "completed": completed,
                "config": configlib.to_dict(self.cfg)}
        self.checkpoints.save(self.offsets[stage] + int(update), tree, meta, policy=policy)

    def restore(self, stage: str, like):
        tree, meta = self.checkpoints.restore(like)
        return tree, int(meta["stage_update"])

    def check_finite(self, stage: str, update: int, metrics: dict) -> None:
        bad = [k for k, v in metrics.items() if not math.isfinite(v)]
        if bad:
            raise TrainingDiverged(
                f"{stage} update {update}: non-finite {', '.join(sorted(bad))}; training stopped and the last good "
                f"checkpoint in {self.checkpoints.directory} is kept (lower the learning rate or check the data)")

    def count_update(self) -> None:
        """Counts one update against `stop_after`; raises `Preempted` when it is used up."""
        if self.updates_left is not None:
            self.updates_left -= 1
            if self.updates_left < 0:
                raise Preempted()

    def should_stop(self) -> bool:
        """True once the time limit has passed or a stop signal came: checkpoint, then `stop()`."""
        return self.out_of_time() or self.signal_received() is not None

    def signal_received(self) -> int | None:
        return None if self.signals is None else self.signals.received

    def stop(self) -> None:
        """Ends the job after its checkpoint: `Interrupted` for a signal, `Preempted` for the time limit."""
        number = self.signal_received()
        if number is not None:
            raise Interrupted(number, checkpointed=True, step=self.checkpoints.latest_step())
        raise Preempted()

    def out_of_time(self) -> bool:
        """True once `run.time_limit_s` (when set) has passed since the job started."""
        limit = self.cfg.run.time_limit_s
        return limit > 0 and time.monotonic() - self.started > limit

    def log(self, stage: str, update: int, metrics: dict) -> dict:
        return self.logger.log(self.offsets[stage] + update, metrics)

    def params_for(self, pool_round: int, purpose: int, bank, kind: str, count: int):
        seed = world.pool_seed(self.cfg.run.seed, pool_round, purpose)
        return world.episode_params(self.env, bank, kind, count, seed)

    def stage_pool(self, stage: str, round_index: int):
        """The training pool of `stage` in round `round_index`: `pool.imitation_kind` episodes for
        the imitation stages, `pool.kind` for PPO; DAgger's and PPO's goal panoramas at a random yaw
        per round (`dagger.goal_yaw_augment`, `ppo.goal_yaw_augment`; BC rolls its own per update)."""
        kind = self.cfg.pool.kind if stage == "ppo" else self.cfg.pool.imitation_kind
        purpose = POOL_PURPOSE[stage]
        params = self.params_for(round_index, purpose, self.train_bank, kind, self.cfg.pool.size)
        if stage in ("dagger", "ppo") and getattr(self.cfg, stage).goal_yaw_augment:
            key = jax.random.PRNGKey(world.pool_seed(self.cfg.run.seed, round_index, purpose + 100))
            params = jax.jit(imitation.augment_goal_yaw)(params, key)
        return params

    def val_params(self):
        """The fixed val pool of `eval.episodes` episodes (built once per job)."""
        if self._val_params is None:
            ecfg = self.cfg.eval
            self._val_params = self.params_for(0, 9, self.val_bank, ecfg.kind, ecfg.episodes)
        return self._val_params

    def first_pool(self, stage: str):
        """`stage_pool(stage, 0)`, built once (by the stage or by its ahead compilation) and kept
        until `release_first_pool`."""
        with self._pool_locks[stage]:
            if stage not in self._first_pools:
                self._first_pools[stage] = self.stage_pool(stage, 0)
            return self._first_pools[stage]

    def release_first_pool(self, stage: str) -> None:
        with self._pool_locks[stage]:
            self._first_pools.pop(stage, None)

    def functions(self, stage: str) -> StageFunctions:
        """The jitted functions of policy stage `stage`, built once per job."""
        if stage not in self._functions:
            self._functions[stage] = stage_functions(self, stage)
        return self._functions[stage]

    def program(self, name: str, jitted: Callable) -> Callable:
        """The ahead-compiled program `name` where one was submitted, else `jitted`."""
        return jitted if self.ahead is None else self.ahead.take(name, jitted)


class PoolRounds:
    """The training pools of successive rounds; while round r trains, round r + 1 is built in a
    background thread, so the host's episode sampling and the pool's goal panoramas overlap the
    device's updates.  `build(r)` must be deterministic in r (pools are seeded by round)."""

    def __init__(self, build, last_round: int, ready: dict | None = None):
        self._build, self._last, self._ready = build, last_round, dict(ready or {})
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pool")
        self._pending = {}

    def get(self, round_index: int):
        """The env params of pool `round_index`, waiting for its build if needed."""
        if round_index in self._ready:
            params = self._ready.pop(round_index)
        else:
            future = self._pending.pop(round_index, None) or self._executor.submit(self._build, round_index)
            params = jax.block_until_ready(future.result())
        if round_index < self._last:
            self._pending[round_index + 1] = self._executor.submit(self._build, round_index + 1)
        return params

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)


# Initialisation is jitted so that it is one compilation, which the persistent compilation cache
# keeps for a resumed run (op-by-op init compiles hundreds of small kernels on every start).
def fresh_policy(cfg: Config, key):
    pano = cfg.env.panorama
    init = jax.jit(policy.init_params, static_argnums=(0, 2))
    return init(cfg.agent, key, (pano.height, pano.width))


def fresh_loc(actor: Actor, cfg: Config, key):
    pano = cfg.env.panorama
    rgb = jnp.zeros((1, pano.height, pano.width, 3), jnp.uint8)
    depth = jnp.zeros((1, pano.height, pano.width, 1), jnp.float32)
    return jax.jit(actor.loc_net.init)(key, rgb, depth)


def run_pretrain(job: Job, loc_variables):
    """Stage 1: contrastive F_loc. Returns the trained F_loc variables."""
    cfg, pcfg = job.cfg, job.cfg.pretrain
    optimizer = optax.adam(pcfg.lr)
    state = pretrain.PretrainState(loc_variables, optimizer.init(loc_variables), jnp.int32(0),
                                   jax.random.fold_in(job.key, 1))
    start = 0
    if job.resume_for("pretrain"):
        state, start = job.restore("pretrain", state)
    # The scene banks are arguments, not closed-over constants: XLA would embed them in the program.
    update = jax.jit(lambda b, s: pretrain.pretrain_update(job.actor.loc_net, optimizer, pcfg, cfg.env.panorama, b, s))
    recall = jax.jit(lambda b, v, k: pretrain.evaluate_recall(job.actor.loc_net, v, pcfg, cfg.env.panorama, b, k))
    bar = progress_bar("pretrain", pcfg.steps, start)
    for step in range(start + 1, pcfg.steps + 1):
        job.count_update()
        state, metrics = update(job.train_bank, state)
        if step % cfg.run.log_every == 0 or step % pcfg.eval_every == 0 or step == pcfg.steps:
            metrics = dict(metrics)
            if step % pcfg.eval_every == 0 or step == pcfg.steps:
                metrics["pretrain/val_recall_at_1"] = recall(job.val_bank, state.variables, jax.random.PRNGKey(step))
            plain = job.log("pretrain", step, metrics)
            job.check_finite("pretrain", step, plain)
            bar.set_postfix(short_postfix(plain, ("pretrain/loss", "pretrain/val_recall_at_1")))
        stopping = job.should_stop()
        if step % cfg.run.checkpoint_every == 0 or step == pcfg.steps or stopping:
            job.save("pretrain", step, state, completed=step == pcfg.steps)
        bar.update(1)
        if stopping and step < pcfg.steps:
            job.stop()
    bar.close()
    return state.variables


def validate(job: Job, variables, loc_variables, step: int) -> dict:
    """Val SR/SPL on a fixed pool of `eval.episodes` episodes."""
    res = evaluate_pool(job.actor, variables, loc_variables, job.val_params(), jax.random.PRNGKey(step),
                        greedy=job.cfg.eval.greedy)
    return {"eval/success": res["success"].mean(), "eval/spl": res["spl"].mean(), "eval/steps": res["steps"].mean()}


@dataclasses.dataclass(frozen=True)
class StageFunctions:
    """The jitted functions of one policy stage (BC, DAgger, PPO).

    update(params, state, carry) -> (state, carry, metrics): one update on pool `params`.
    new_carry(params, round) -> carry: the stage's envs (BC: expert streams) started on a pool.
    probe(params, state, key) -> scalar, or None: BC's unweighted CE on one fresh clip of a pool.
    """

    optimizer: optax.GradientTransformation
    state_key: jnp.ndarray
    update: Callable
    new_carry: Callable
    probe: Callable | None = None


STAGE_KEY_IDS = {"bc": (2, 20), "dagger": (5, 50), "ppo": (3, 4)}  # fold-ins: train-state key, carries' key
VIS_PRETRAIN_KEY_ID = 60


def stage_functions(job: Job, stage: str) -> StageFunctions:
    """Builds the jitted functions of `stage` (see `StageFunctions`)."""
    scfg = getattr(job.cfg, stage)
    state_id, carry_id = STAGE_KEY_IDS[stage]
    carry_key = jax.random.fold_in(job.key, carry_id)
    state_key = jax.random.fold_in(job.key, state_id)
    if stage == "bc":
        actor = job.actor
        return StageFunctions(
            optimizer=bc.bc_optimizer(scfg), state_key=state_key,
            update=jax.jit(lambda p, s, c: bc.bc_update(actor, scfg, p, s, c)),
            new_carry=jax.jit(lambda p, r: bc.initial_streams(actor, scfg, p, jax.random.fold_in(carry_key, r))),
            probe=jax.jit(lambda p, s, k: bc.clip_ce(actor, scfg, p, s, k)))
    actor = job.actor_for(scfg.noise)
    if stage == "dagger":
        return StageFunctions(
            optimizer=dagger.dagger_optimizer(scfg), state_key=state_key,
            update=jax.jit(lambda p, s, c: dagger.dagger_update(actor, scfg, p, s, c)),
            new_carry=jax.jit(lambda p, r: dagger.initial_carry(actor, scfg, p, jax.random.fold_in(carry_key, r))))
    return StageFunctions(
        optimizer=ppo.ppo_optimizer(scfg), state_key=state_key,
        update=jax.jit(lambda p, s, c: ppo.ppo_update(actor, scfg, p, s, c)),
        new_carry=jax.jit(lambda p, r: actor.initial_carry(p, jax.random.fold_in(carry_key, r), scfg.num_envs)))


def compile_ahead(job: Job, stage: str, variables, loc_variables) -> None:
    """Submits the update (and BC's probe) of `stage` to `job.ahead`, compiled for the shapes of
    its first pool and of a fresh train state of `variables` (the stages before keep the shapes)."""
    fns = job.functions(stage)

    @functools.cache
    def shapes():
        params = job.first_pool(stage)
        state = jax.eval_shape(lambda v, lv: new_train_state(v, lv, fns.optimizer, fns.state_key),
                               variables, loc_variables)
        return params, state, jax.eval_shape(fns.new_carry, params, 0)

    job.ahead.submit(f"{stage}/update", lambda: fns.update.lower(*shapes()).compile())
    if fns.probe is not None and job.cfg.eval.every:
        job.ahead.submit(f"{stage}/probe", lambda: fns.probe.lower(*shapes()[:2], fns.state_key).compile())


def run_bc(job: Job, variables, loc_variables):
    """Stage 2: behaviour cloning on expert streams clipped at random phases. Returns the policy variables."""
    cfg = job.cfg
    fns = job.functions("bc")
    params0 = job.first_pool("bc")
    pretrained = {}
    if job.shared_encoder_metrics is not None:
        pretrained = job.shared_encoder_metrics
    elif not job.resume_for("bc"):
        if cfg.vis_pretrain.steps:
            variables, pretrained = run_vis_pretrain(job, variables, params0)
        encoders.save(job.run_dir, configlib.to_dict(cfg), variables, loc_variables, pretrained)
    state = new_train_state(variables, loc_variables, fns.optimizer, fns.state_key)
    streams = fns.new_carry(params0, 0)
    start = 0
    if job.resume_for("bc"):
        (state, streams), start = job.restore("bc", (state, streams))
    update = job.program("bc/update", fns.update)
    fresh = job.params_for(0, 8, job.train_bank, cfg.pool.imitation_kind, cfg.pool.size) if cfg.eval.every else None
    ce = job.program("bc/probe", fns.probe) if cfg.eval.every else None
    job.release_first_pool("bc")

    def probe(params, s, u):
        """CE on the training pool and on a pool never trained on (memorisation shows as a gap)."""
        k_train, k_fresh = jax.random.split(jax.random.PRNGKey(u))
        return {"bc/ce_train_pool": ce(params, s, k_train), "bc/ce_fresh_pool": ce(fresh, s, k_fresh)}

    def step_fn(p, s, c):
        s, c, m = update(p, s, c)
        return s, m, c

    return policy_loop(job, "bc", cfg.bc.updates, start, state, step_fn, streams, ("bc/action_ce", "bc/accuracy"),
                       ready_pools={0: params0}, new_carry=fns.new_carry, probe=probe, first_record=pretrained)


def run_vis_pretrain(job: Job, variables, env_params):
    """F_vis pretrained on the goal's direction (`train.direction`) on BC's first pool, before BC's
    first update; a resumed BC skips it (its checkpoints hold the result), and a BC restarted
    before its first checkpoint repeats it exactly (same key, same pool).
    -> (policy variables, with the head as params["direction_head"] under agent.direction_input, {"vis_pretrain/loss", "vis_pretrain/within_45deg" of its last step, the
    same on views of the val pool's episodes ("vis_pretrain/val_…"), "vis_pretrain/wall_s"}), the
    latter for BC's first record in metrics.jsonl."""
    vcfg = job.cfg.vis_pretrain
    bar = progress_bar("vis_pretrain", vcfg.steps, 0)
    last = {}

    def log(step, metrics):
        last.update(metrics)
        bar.update(step - bar.n)
        bar.set_postfix(short_postfix(metrics, ("vis_pretrain/loss", "vis_pretrain/val_within_45deg")))

    t0 = time.perf_counter()
    try:
        variables, head = direction.pretrain_direction(job.actor, vcfg, env_params, variables,
                                                       jax.random.fold_in(job.key, VIS_PRETRAIN_KEY_ID), log=log,
                                                       held_out=job.val_params())
    finally:
        bar.close()
    if job.cfg.agent.direction_input:
        variables = direction.with_policy_head(variables, head, keep_near=job.cfg.agent.direction_near)
    return variables, {**last, "vis_pretrain/wall_s": time.perf_counter() - t0}


def run_rollout_stage(job: Job, stage: str, variables, loc_variables, shown: tuple[str, ...]):
    """A stage whose updates act in envs carried across updates (DAgger, PPO): its state, its carry
    (restarted at each pool round), resume, then `policy_loop`.  Returns the policy variables."""
    fns = job.functions(stage)
    state = new_train_state(variables, loc_variables, fns.optimizer, fns.state_key)
    params0 = job.first_pool(stage)
    carry = fns.new_carry(params0, 0)
    start = 0
    if job.resume_for(stage):
        (state, carry), start = job.restore(stage, (state, carry))
    update = job.program(f"{stage}/update", fns.update)
    job.release_first_pool(stage)

    def step_fn(p, s, c):
        s, c, m = update(p, s, c)
        return s, m, c

    return policy_loop(job, stage, getattr(job.cfg, stage).updates, start, state, step_fn, carry, shown,
                       ready_pools={0: params0}, new_carry=fns.new_carry)


def run_dagger(job: Job, variables, loc_variables):
    """Stage 3: DAgger (the learner acts with noise, the expert labels). Returns the policy variables."""
    return run_rollout_stage(job, "dagger", variables, loc_variables,
                             ("dagger/action_ce", "dagger/success", "dagger/beta"))


def run_ppo(job: Job, variables, loc_variables):
    """Stage 4: PPO. Returns the policy variables."""
    return run_rollout_stage(job, "ppo", variables, loc_variables, ("train/success", "train/spl", "train/policy"))


def policy_loop(job: Job, stage: str, total: int, start: int, state: TrainState, step_fn, carry, shown,
                ready_pools: dict | None = None, new_carry=None, probe=None, first_record: dict | None = None):
    """The host loop shared by BC, DAgger and PPO: pool refresh, update, log, validate, checkpoint.
    `ready_pools` maps rounds to env params already built (the same as `job.stage_pool` gives).
    new_carry(params, round): the envs' carry restarted on a new round's pool (their episodes
    index the pool).  probe(params, state, update): extra metrics on validation updates.
    first_record: metrics of work done before the loop, logged with its first record."""
    cfg = job.cfg
    print(f"{stage}: {replay_mode(cfg.agent, train=True)} replay", file=sys.stderr, flush=True)
    pools = PoolRounds(lambda r: job.stage_pool(stage, r),
                       last_round=(total - 1) // cfg.pool.refresh_every, ready=ready_pools)
    bar = progress_bar(stage, total, start)
    params, pool_round, meter = None, None, Meter(stage, cfg)
    meter.timings.update(first_record or {})
    try:
        for update in range(start + 1, total + 1):
            job.count_update()
            round_index = (update - 1) // cfg.pool.refresh_every
            if round_index != pool_round:
                t0 = time.perf_counter()
                params, pool_round = pools.get(round_index), round_index
                meter.timings[f"{stage}/pool_build_s"] = time.perf_counter() - t0  # waiting included
                if new_carry is not None and round_index > 0 and update == round_index * cfg.pool.refresh_every + 1:
                    carry = new_carry(params, round_index)
            t0 = time.perf_counter()
            state, metrics, carry = step_fn(params, state, carry)
            if update == start + 1:
                jax.block_until_ready(state.params)
                meter.timings[f"{stage}/first_update_s"] = time.perf_counter() - t0  # compilation included
            if update % cfg.run.log_every == 0 or update == total or validates(cfg, update, total):
                if probe is not None and validates(cfg, update, total):
                    metrics = {**metrics, **probe(params, state, update)}
                plain = job.log(stage, update, meter.complete(job, update, total, state, metrics))
                job.check_finite(stage, update, plain)
                bar.set_postfix(short_postfix(plain, shown + (f"{stage}/sps", "eval/success")))
            stopping = job.should_stop()
            if update % cfg.run.checkpoint_every == 0 or update == total or stopping:
                save_policy_state(job, stage, update, total, state, carry)
            bar.update(1)
            if stopping and update < total:
                job.stop()
    finally:
        pools.close()
        bar.close()
    return state.variables, state.loc_variables


class Meter:
    """Adds to a logged update's metrics the throughput since the last log, the host-side timings
    gathered since then, and (on eval updates) val SR/SPL."""

    def __init__(self, stage: str, cfg: Config):
        self.stage, self.cfg, self.tick, self.timings = stage, cfg, time.perf_counter(), {}
        self.steps_per_update = env_steps_per_update(cfg, stage)

    def complete(self, job: Job, update: int, total: int, state: TrainState, metrics: dict) -> dict:
        logged = update % self.cfg.run.log_every == 0 or update == total
        metrics, self.timings = {**metrics, **self.timings}, {}
        jax.block_until_ready(state.params)
        now = time.perf_counter()
        metrics[f"{self.stage}/sps"] = self.steps_per_update * (self.cfg.run.log_every if logged else 1) / (now - self.tick)
        self.tick = now
        if validates(self.cfg, update, total):
            metrics.update(validate(job, state.variables, state.loc_variables, update))
        return metrics


def validates(cfg: Config, update: int, total: int) -> bool:
    """True on the updates that run val episodes: every `eval.every` and the stage's last (none if 0)."""
    every = cfg.eval.every
    return every > 0 and (update % every == 0 or update == total)


def save_policy_state(job: Job, stage: str, update: int, total: int, state: TrainState, carry) -> None:
    """Checkpoints a BC/PPO state (with PPO's env carry), refusing to save non-finite parameters."""
    if not bool(all_finite(state.params)):
        raise TrainingDiverged(f"{stage} update {update}: parameters became non-finite; training stopped and "
                               f"the last good checkpoint in {job.checkpoints.directory} is kept")
    job.save(stage, update, state if carry is None else (state, carry), completed=update == total,
             policy={"variables": state.variables, "loc_variables": state.loc_variables})


def run(cfg: Config, run_dir: str | Path, resume: bool = False, tensorboard: bool = True,
        stop_after: int | None = None):
    """Runs every stage of `cfg.run.stages`. Returns (policy variables, F_loc variables).

    `stop_after` stops the job (returning None) after that many updates in this call, as a
    preemption would, and so does `run.time_limit_s` (after checkpointing); `resume=True` then
    continues from the latest checkpoint.  SIGINT / SIGTERM make it checkpoint at the next
    update boundary and raise `stopping.Interrupted` (at once, before training begins).
    """
    with StopSignals() as signals:
        job = Job(cfg, run_dir, resume=resume, tensorboard=tensorboard, stop_after=stop_after)
        job.signals, signals.armed = signals, True
        try:
            k_pol, k_loc = jax.random.split(jax.random.fold_in(job.key, 0))
            variables, loc_variables = fresh_policy(cfg, k_pol), fresh_loc(job.actor, cfg, k_loc)
            if cfg.run.encoders_from and job.resume_meta is None:
                variables, loc_variables, job.shared_encoder_metrics = encoders.load(
                    cfg.run.encoders_from, configlib.to_dict(cfg), BOOKKEEPING_KEYS, variables, loc_variables)
            if cfg.run.compile_ahead and job.mesh.size == 1 and safe_to_compile_ahead():  # shardings are not known ahead
                job.ahead = AheadCompiler()
                for stage in cfg.run.stages:
                    if stage in POLICY_STAGES and not job.skip(stage):
                        compile_ahead(job, stage, variables, loc_variables)
            for stage in cfg.run.stages:
                if job.skip(stage):
                    continue
                if job.signal_received() is not None:  # it came in the previous stage's last update
                    raise Interrupted(job.signal_received(), checkpointed=True, step=job.checkpoints.latest_step())
                if stage == "pretrain":
                    loc_variables = run_pretrain(job, loc_variables)
                elif stage == "bc":
                    variables, loc_variables = run_bc(job, variables, loc_variables)
                elif stage == "dagger":
                    variables, loc_variables = run_dagger(job, variables, loc_variables)
                else:
                    variables, loc_variables = run_ppo(job, variables, loc_variables)
                job.resume_meta = None
        except Preempted:
            return None
        finally:
            if job.ahead is not None:
                job.ahead.close()
            job.logger.close()
        return variables, loc_variables
