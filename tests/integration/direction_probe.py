"""What F_vis can read of the goal's direction: an F_vis of the recipe's config (test_learning.py)
and a small MLP regressed, on the (current, goal) panoramas of random poses in the trivial room, to
(cos, sin) of the shortest path's direction relative to the agent's heading
(`geodesic.best_heading_offset`, the label of the bearing head).  Fresh poses every step.

    python -m tests.integration.direction_probe [--steps N] [--batch B] [key=value ...] > probe.jsonl

One JSON line every `--every` steps: the training loss, and on the held-out episodes the loss, the
share of predictions within 45° of the true direction and the share on the right side (left/right).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from memonav_jax import world
from memonav_jax.agent.encoders import VisualEncoder
from memonav_jax.env import geodesic
from memonav_jax.train import losses
from tests.integration.test_learning import recipe_config

WALL_CLEARANCE = 0.35  # metres: poses are drawn this far inside the room's walls


class DirectionProbe(nn.Module):
    """F_vis (one instance for both panoramas) -> [e_cur, e_goal] -> MLP -> (B, 2)."""

    base_width: int
    out_dim: int
    blocks: tuple[int, ...]

    @nn.compact
    def __call__(self, rgb, depth, goal_rgb, goal_depth):
        """rgb, goal_rgb (B, H, W, 3) uint8; depth, goal_depth (B, H, W, 1) -> (B, 2) float32."""
        batch = rgb.shape[0]
        both = VisualEncoder(self.base_width, self.out_dim, self.blocks)(
            jnp.concatenate([rgb, goal_rgb]), jnp.concatenate([depth, goal_depth]))
        x = jnp.concatenate([both[:batch], both[batch:]], axis=-1)
        for width in (64, 64):
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(2)(x)


def sample_views(env, params, room_size: float, key, n: int):
    """n random poses of random pool episodes -> (observation dict of (n, ...), offset (n,) radians)."""
    k_ep, k_xy, k_yaw = jax.random.split(key, 3)
    episode = jax.random.randint(k_ep, (n,), 0, params.pool.goals.shape[0])
    xy = jax.random.uniform(k_xy, (n, 2), minval=WALL_CLEARANCE, maxval=room_size - WALL_CLEARANCE)
    yaw = jax.random.uniform(k_yaw, (n, 1), minval=-np.pi, maxval=np.pi)
    pose = jnp.concatenate([xy, yaw], axis=-1)
    obs = jax.vmap(env.observation_at, in_axes=(None, 0, None, 0, None))(params, episode, 0, pose, 0)
    expert = geodesic.expert_for(env.config.success_distance)
    offset = jax.vmap(lambda e, p: geodesic.best_heading_offset(params.pool.fields[e, 0], p, expert))(episode, pose)
    return obs, offset


def held_out_scores(pred, offset) -> dict:
    """pred (n, 2), offset (n,) -> loss, share within 45°, share on the right side."""
    error = jnp.abs(jnp.angle(jnp.exp(1j * (jnp.arctan2(pred[:, 1], pred[:, 0]) - offset))))
    return {"held_loss": losses.bearing_loss(pred, offset), "held_within_45deg": jnp.mean(error < np.radians(45)),
            "held_side": jnp.mean(jnp.sign(pred[:, 1]) == jnp.sign(jnp.sin(offset)))}


def run(cfg, steps: int, batch: int, every: int, lr: float = 3e-3, log=print, seed: int = 1):
    """Trains the probe of cfg.agent's F_vis for `steps` steps; calls `log` with a dict every `every`.
    `seed` initialises the probe.  -> its trained variables (F_vis under "VisualEncoder_0")."""
    env, bank = world.make_env(cfg), world.scene_bank(cfg, "train")
    train = world.episode_params(env, bank, "1goal_easy", 512, 0)
    held = world.episode_params(env, bank, "1goal_easy", 64, 1)
    room = float(cfg.scenes.room_size)
    net = DirectionProbe(cfg.agent.vis_base_width, cfg.agent.embed_dim, tuple(cfg.agent.vis_blocks))
    apply = lambda v, obs: net.apply(v, obs["rgb"], obs["depth"], obs["goal_rgb"], obs["goal_depth"])
    # jitted, the views and the init: op by op they compile each of their hundreds of ops anew
    obs = jax.jit(lambda k: sample_views(env, train, room, k, 2)[0])(jax.random.PRNGKey(0))
    variables = jax.jit(net.init)(jax.random.PRNGKey(seed), obs["rgb"], obs["depth"], obs["goal_rgb"], obs["goal_depth"])
    optimizer = optax.adam(lr)
    opt_state = optimizer.init(variables["params"])

    @jax.jit
    def step(variables, opt_state, key):
        obs, offset = sample_views(env, train, room, key, batch)
        loss_of = lambda p: losses.bearing_loss(apply({**variables, "params": p}, obs), offset)
        loss, grads = jax.value_and_grad(loss_of)(variables["params"])
        updates, opt_state = optimizer.update(grads, opt_state)
        return {**variables, "params": optax.apply_updates(variables["params"], updates)}, opt_state, loss

    @jax.jit
    def held_out(variables, key):
        obs, offset = sample_views(env, held, room, key, 512)
        return held_out_scores(apply(variables, obs), offset)

    begin, window = time.perf_counter(), []
    for i in range(steps):
        variables, opt_state, loss = step(variables, opt_state, jax.random.PRNGKey(100 + i))
        window.append(float(loss))
        if (i + 1) % every == 0 or i == steps - 1:
            scores = {k: round(float(v), 4) for k, v in held_out(variables, jax.random.PRNGKey(7)).items()}
            log({"step": i + 1, "train_loss": round(float(np.mean(window)), 4), **scores,
                 "vis_base_width": cfg.agent.vis_base_width, "embed_dim": cfg.agent.embed_dim,
                 "panorama": [cfg.env.panorama.height, cfg.env.panorama.width],
                 "seconds": round(time.perf_counter() - begin, 1)})
            window = []
    return variables


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--every", type=int, default=250)
    p.add_argument("--seed", type=int, default=1, help="the probe's initialisation")
    p.add_argument("overrides", nargs="*", help="config overrides on top of the recipe, e.g. agent.vis_base_width=16")
    args = p.parse_args(argv)
    cfg = recipe_config(*args.overrides)
    run(cfg, args.steps, args.batch, args.every, log=lambda row: print(json.dumps(row), flush=True), seed=args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
