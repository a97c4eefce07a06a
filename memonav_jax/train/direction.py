"""F_vis pretraining on the goal's direction (beyond the paper, before BC).

The policy's F_vis embeds the current and the goal panorama; a small head reads [e_cur, e_goal]
and is regressed to (cos, sin) of the shortest path's direction relative to the agent's heading
(`geodesic.best_heading_offset`), at random reachable poses of random pool episodes, fresh every
step.  Behaviour cloning alone sees the expert's own states, where the direction is mostly "ahead"
and the previous action predicts the next: there F_vis learns little of where the goal lies
(docs/RESULTS.md, "Learning on a trivial scene").  Only F_vis's parameters (and its input
statistics) change in the policy; the head is returned beside them, and the policy keeps it as an
input with `agent.direction_input` (else it is dropped).

With `near_coef > 0` the head also reads whether the goal lies within the env's success radius
(a third output, a logit trained by binary cross-entropy), and `near_share` of each batch's poses
are drawn there, so that F_vis carries what STOP needs as well as where to turn.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from memonav_jax.acting.actor import Actor
from memonav_jax.agent import policy
from memonav_jax.agent.direction_head import DirectionHead
from memonav_jax.agent.observation import ImageObservation
from memonav_jax.config import VisPretrainConfig
from memonav_jax.env import geodesic
from memonav_jax.env.navenv import EnvParams
from memonav_jax.env.scenes.scene import GRID_CELL
from memonav_jax.train import losses


def head_outputs(cfg: VisPretrainConfig) -> int:
    return 3 if cfg.near_coef > 0 else 2


@struct.dataclass
class Views:
    """A batch of pretraining views: obs (B, ...) the current and goal panoramas, offset (B,) the
    path's direction relative to the heading (radians), distance (B,) the geodesic distance to the
    goal (metres)."""

    obs: ImageObservation
    offset: jnp.ndarray
    distance: jnp.ndarray


@struct.dataclass
class DirectionState:
    """The pretraining carry: the policy's variables (F_vis trained), the head's parameters, one
    optimizer state over both, the step and the key."""

    variables: dict
    head: dict
    opt_state: optax.OptState
    step: jnp.ndarray
    key: jnp.ndarray


def reachable_poses(env_params: EnvParams, episode, key, within: float | None = None) -> jnp.ndarray:
    """(n, 3) random poses [x, y, yaw]: for each episode (n,) a uniform cell where its first goal's
    distance field is finite (reachable), and below `within` metres when given (any reachable cell
    where no cell is that near), jittered within the cell, and a uniform yaw."""
    k_cell, k_jitter, k_yaw = jax.random.split(key, 3)
    fields = env_params.pool.fields[episode, 0]  # (n, G0, G1)
    n, g0, g1 = fields.shape
    flat = fields.reshape(n, -1).astype(jnp.float32)
    usable = jnp.isfinite(flat)
    if within is not None:
        near = usable & (flat < within)
        usable = jnp.where(near.any(axis=1, keepdims=True), near, usable)
    logits = jnp.where(usable, 0.0, -jnp.inf)
    cell = jax.random.categorical(k_cell, logits)
    index = jnp.stack([cell // g1, cell % g1], axis=-1).astype(jnp.float32)
    xy = (index + jax.random.uniform(k_jitter, (n, 2))) * GRID_CELL
    yaw = jax.random.uniform(k_yaw, (n, 1), minval=-np.pi, maxval=np.pi)
    return jnp.concatenate([xy, yaw], axis=-1)


def sample_views(actor: Actor, env_params: EnvParams, key, batch: int, near_share: float = 0.0) -> Views:
    """`batch` random reachable poses, the first round(near_share · batch) of them where the goal
    lies within the env's success radius -> Views (batch, ...)."""
    k_episode, k_pose = jax.random.split(key)
    episode = jax.random.randint(k_episode, (batch,), 0, env_params.pool.goals.shape[0])
    pose = reachable_poses(env_params, episode, k_pose)
    success = actor.env.config.success_distance
    num_near = int(round(near_share * batch))
    if num_near:
        near = reachable_poses(env_params, episode[:num_near], jax.random.fold_in(k_pose, 1), within=success)
        pose = pose.at[:num_near].set(near)
    obs = jax.vmap(actor.env.observation_at, in_axes=(None, 0, None, 0, None))(env_params, episode, 0, pose, 0)
    expert = actor.env.expert_config()
    fields = env_params.pool.fields[episode, 0]
    offset = jax.vmap(lambda f, p: geodesic.best_heading_offset(f, p, expert))(fields, pose)
    distance = jax.vmap(lambda f, p: geodesic.distance_at(f, p[:2]))(fields, pose)
    return Views(ImageObservation.from_dict(obs), offset, distance)


def predict(actor: Actor, cfg: VisPretrainConfig, variables: dict, head: dict, obs: ImageObservation):
    """The head's outputs (B, 2 or 3): (cos, sin), then the near logit when cfg.near_coef > 0, from
    F_vis of obs's current and goal panoramas."""
    batch = obs.current.rgb.shape[0]
    both = policy.encode_panoramas(variables, actor.cfg, jnp.concatenate([obs.current.rgb, obs.goal.rgb]),
                                   jnp.concatenate([obs.current.depth, obs.goal.depth]))
    return DirectionHead(cfg.head_width, head_outputs(cfg)).apply(
        head, jnp.concatenate([both[:batch], both[batch:]], axis=-1))


def pretraining_loss(cfg: VisPretrainConfig, pred, views: Views, success_distance: float):
    """bearing loss of pred[:, :2], plus near_coef × the binary cross-entropy of pred[:, 2] against
    distance < success_distance when near_coef > 0 -> ()."""
    loss = losses.bearing_loss(pred[:, :2], views.offset)
    if cfg.near_coef > 0:
        near = (views.distance < success_distance).astype(jnp.float32)
        loss = loss + cfg.near_coef * optax.sigmoid_binary_cross_entropy(pred[:, 2], near).mean()
    return loss


def scores(cfg: VisPretrainConfig, pred, views: Views, success_distance: float, prefix: str) -> dict:
    """{prefix + "within_45deg"}, and with the near head {prefix + "near_accuracy"} (the share of
    views whose logit's sign says rightly whether the goal is within the success radius)."""
    out = {f"{prefix}within_45deg": within_45deg(pred[:, :2], views.offset)}
    if cfg.near_coef > 0:
        out[f"{prefix}near_accuracy"] = jnp.mean((pred[:, 2] > 0) == (views.distance < success_distance))
    return out


def optimizer(cfg: VisPretrainConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.lr)


def new_state(actor: Actor, cfg: VisPretrainConfig, variables: dict, key) -> DirectionState:
    """A fresh carry for the policy variables `variables` (a new head, Adam over F_vis + head)."""
    k_head, key = jax.random.split(key)
    head = DirectionHead(cfg.head_width, head_outputs(cfg)).init(
        k_head, jnp.zeros((1, 2 * actor.cfg.embed_dim), jnp.float32))
    trained = (variables["params"]["visual_encoder"], head)
    return DirectionState(variables, head, optimizer(cfg).init(trained), jnp.int32(0), key)


def direction_update(actor: Actor, cfg: VisPretrainConfig, env_params: EnvParams, state: DirectionState):
    """One step on a fresh batch of views -> (state, {"vis_pretrain/loss", "vis_pretrain/within_45deg",
    and "vis_pretrain/near_accuracy" with the near head})."""
    key, k_views = jax.random.split(state.key)
    views = sample_views(actor, env_params, k_views, cfg.batch, cfg.near_share)
    stats = actor.updated_input_stats(state.variables["batch_stats"], views.obs)
    success = actor.env.config.success_distance

    def loss_of(trained):
        vis, head = trained
        variables = {"params": {**state.variables["params"], "visual_encoder": vis}, "batch_stats": stats}
        pred = predict(actor, cfg, variables, head, views.obs)
        return pretraining_loss(cfg, pred, views, success), pred

    trained = (state.variables["params"]["visual_encoder"], state.head)
    (loss, pred), grads = jax.value_and_grad(loss_of, has_aux=True)(trained)
    updates, opt_state = optimizer(cfg).update(grads, state.opt_state, trained)
    vis, head = optax.apply_updates(trained, updates)
    variables = {"params": {**state.variables["params"], "visual_encoder": vis}, "batch_stats": stats}
    metrics = {"vis_pretrain/loss": loss, **scores(cfg, pred, views, success, "vis_pretrain/")}
    return DirectionState(variables, head, opt_state, state.step + 1, key), metrics


def with_policy_head(variables: dict, head: dict, keep_near: bool = False) -> dict:
    """The policy variables with the pretrained head as params["direction_head"] (what
    `agent.direction_input` reads), its output layer cut to (cos, sin) when it has the near logit
    and `keep_near` (`agent.direction_near`) is off."""
    params = jax.tree_util.tree_map(lambda x: x, head["params"])
    last = f"Dense_{len(params) - 1}"
    if not keep_near:
        params[last] = {"kernel": params[last]["kernel"][:, :2], "bias": params[last]["bias"][:2]}
    return {**variables, "params": {**variables["params"], "direction_head": params}}


def within_45deg(pred: jnp.ndarray, offset: jnp.ndarray) -> jnp.ndarray:
    """The share of predictions (B, 2) (cos, sin) within 45° of the true directions offset (B,) radians."""
    error = jnp.abs(jnp.angle(jnp.exp(1j * (jnp.arctan2(pred[:, 1], pred[:, 0]) - offset))))
    return jnp.mean(error < np.radians(45.0))


def with_other_goals(obs: ImageObservation) -> ImageObservation:
    """obs (B, ...) with each view's goal panorama replaced by the next view's (a roll by one)."""
    return obs.replace(goal=jax.tree_util.tree_map(lambda x: jnp.roll(x, 1, axis=0), obs.goal))


def held_out_scores(actor: Actor, cfg: VisPretrainConfig, state: DirectionState, env_params: EnvParams, key):
    """{"vis_pretrain/val_loss", "vis_pretrain/val_within_45deg" (and "vis_pretrain/val_near_accuracy")}
    of the head on `cfg.batch` random views of `env_params`'s episodes (e.g. the val houses'),
    drawn as in training (`near_share`), without an update; and the same scores with the suffix
    "_other_goal" ("vis_pretrain/val_within_45deg_other_goal", "vis_pretrain/val_near_accuracy_other_goal"),
    the views scored with each view given another view's goal panorama: as high as without the
    suffix when the head reads the current view alone (the layout's open directions, or a look of
    being near some goal), not the goal."""
    views = sample_views(actor, env_params, key, cfg.batch, cfg.near_share)
    pred = predict(actor, cfg, state.variables, state.head, views.obs)
    blind = predict(actor, cfg, state.variables, state.head, with_other_goals(views.obs))
    success = actor.env.config.success_distance
    blind_scores = scores(cfg, blind, views, success, "vis_pretrain/val_")
    return {"vis_pretrain/val_loss": pretraining_loss(cfg, pred, views, success),
            **scores(cfg, pred, views, success, "vis_pretrain/val_"),
            **{f"{name}_other_goal": value for name, value in blind_scores.items()}}


def pretrain_direction(actor: Actor, cfg: VisPretrainConfig, env_params: EnvParams, variables: dict, key,
                       log=None, held_out: EnvParams | None = None) -> tuple[dict, dict]:
    """`cfg.steps` direction updates of the policy's F_vis -> (the policy variables, the head's variables).
    log(step, metrics) is called every 100 steps and at the last, with `held_out_scores` on the
    episodes of `held_out` (the same views each time) when it is given."""
    state = new_state(actor, cfg, variables, key)
    # The env params are arguments, not closed-over constants: XLA would embed the pool in the program.
    update = jax.jit(lambda p, s: direction_update(actor, cfg, p, s))
    score = jax.jit(lambda p, s: held_out_scores(actor, cfg, s, p, jax.random.PRNGKey(0)))
    for step in range(1, cfg.steps + 1):
        state, metrics = update(env_params, state)
        if log is not None and (step % 100 == 0 or step == cfg.steps):
            metrics = {**metrics, **(score(held_out, state) if held_out is not None else {})}
            log(step, {k: float(v) for k, v in metrics.items()})
    return state.variables, state.head
