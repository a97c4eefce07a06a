"""What one env-step of training costs, piece by piece: each piece timed alone on a large batch.

    python -m tools.bench_pieces --config configs/memonav.yaml agent.compute_dtype=bfloat16
    python -m tools.bench_pieces --config configs/quick.yaml --panoramas 64 --envs 16 --repeats 1   # CPU smoke

One JSON line per piece with its seconds per call, microseconds per item (panorama or agent
step) and items/s.  Pieces (each compiles in seconds, unlike a whole paper-sized update):
  render          re-rendering N panoramas from stored poses (`NavEnv.observation_at`)
  f_loc           F_loc forward on N panoramas (frozen)
  f_vis_forward   F_vis forward on N panoramas
  f_vis_grad      F_vis forward + backward on N panoramas (a training replay's encoder work)
  agent_forward   one recurrent agent step (memory update, GATv2, decoders, LSTM) for B envs,
                  the encoders' embeddings given
  agent_grad      the same step's forward + backward
A BC env-step costs about render ×3 + f_loc + f_vis_forward + f_vis_grad + agent_grad
(expert render, replay render and its rematerialisation; the replay's rematerialised F_vis).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from memonav_jax.cli import entry_point, parse_with_overrides, refusing
from tools.timing import progress, timed


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/memonav.yaml")
    p.add_argument("--panoramas", type=int, default=2048, help="panoramas per encoder / render call (N)")
    p.add_argument("--envs", type=int, default=1024, help="envs per agent step (B)")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per piece")
    p.add_argument("--scenes", type=int, default=4, help="training scenes in the bank")
    p.add_argument("--cost", action="store_true",
                   help="print XLA's cost analysis (FLOPs, bytes accessed per item) instead of timing")
    p.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. agent.compute_dtype=bfloat16")
    args = parse_with_overrides(p, argv)
    for name in ("panoramas", "envs", "repeats", "scenes"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    return args


def agent_inputs(cfg, key, batch: int):
    """(state, obs, loc, episode_start, goal_changed) for one agent step of `batch` envs."""
    import jax
    import jax.numpy as jnp

    from memonav_jax.agent import policy
    from memonav_jax.agent.observation import EmbeddedObservation

    k_e, k_g, k_l = jax.random.split(key, 3)
    dim = cfg.agent.embed_dim
    obs = EmbeddedObservation(embedding=jax.random.normal(k_e, (batch, dim)),
                              goal_embedding=jax.random.normal(k_g, (batch, dim)))
    flags = jnp.zeros((batch,), bool)
    return policy.initial_agent_state(cfg.agent, batch), obs, jax.random.normal(k_l, (batch, dim)), flags, flags


def pieces(actor, cfg, env_params, variables, loc_variables, key, panoramas: int, envs: int):
    """{piece: (fn, args, items per call)}."""
    import jax
    import jax.numpy as jnp

    from memonav_jax.agent import policy
    from memonav_jax.agent.observation import ImageObservation

    ep = actor.reset(env_params, key, panoramas).episode
    observe = jax.vmap(actor.env.observation_at, in_axes=(None, 0, 0, 0, 0))
    render = lambda p, e: observe(p, e.episode, e.goal_index, e.pose, e.step)
    panorama = ImageObservation.from_dict(jax.jit(render)(env_params, ep)).current
    encode = lambda v, pano: policy.encode_panoramas(v, actor.cfg, pano.rgb, pano.depth)

    def encode_grad(params, pano):
        loss = lambda pr: encode({**variables, "params": pr}, pano).astype(jnp.float32).sum()
        return jax.grad(loss)(params)

    state, a_obs, loc, start, changed = agent_inputs(cfg, key, envs)

    def step(params):
        v = {**variables, "params": params}
        out, _ = policy.agent_step(v, state, a_obs, loc, start, changed, actor.cfg, key, train=True)
        return out.logits.astype(jnp.float32).sum() + out.value.astype(jnp.float32).sum()

    return {
        "render": (render, (env_params, ep), panoramas),
        "f_loc": (actor.localise, (loc_variables, panorama), panoramas),
        "f_vis_forward": (encode, (variables, panorama), panoramas),
        "f_vis_grad": (encode_grad, (variables["params"], panorama), panoramas),
        "agent_forward": (step, (variables["params"],), envs),
        "agent_grad": (jax.grad(step), (variables["params"],), envs),
    }


def cost_per_item(fn, fn_args, items: int) -> dict:
    """XLA's FLOPs and bytes accessed per item of jitted `fn(*fn_args)` (compiled, not run)."""
    import jax

    cost = jax.jit(fn).lower(*fn_args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return {"gflop_per_item": cost.get("flops", 0.0) / items / 1e9,
            "mb_accessed_per_item": cost.get("bytes accessed", 0.0) / items / 1e6}


def ppo_gflop_per_env_step(gflop: dict[str, float], epochs: int, remat: bool, train_vis: bool = True) -> float:
    """Model GFLOP of one PPO env-step from the pieces' GFLOP per item (`cost_per_item`).

    The rollout renders, runs F_loc, F_vis and the agent step; each epoch's replay re-renders and
    runs F_vis and the agent step with gradients, and their forwards once more when rematerialised.
    train_vis False (a frozen F_vis): the replay runs F_vis forward once, with no backward to
    rematerialise it for.
    """
    rollout = gflop["render"] + gflop["f_loc"] + gflop["f_vis_forward"] + gflop["agent_forward"]
    replay = gflop["render"] + (gflop["f_vis_grad"] if train_vis else gflop["f_vis_forward"]) + gflop["agent_grad"]
    if remat:
        replay += (gflop["f_vis_forward"] if train_vis else 0.0) + gflop["agent_forward"]
    return rollout + epochs * replay


@entry_point
def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import jax

    from memonav_jax import configlib, world
    from memonav_jax.acting.actor import Actor
    from memonav_jax.config import load_config
    from memonav_jax.train import job as job_lib

    with refusing(configlib.ConfigError):
        cfg = load_config(args.config, args.overrides + [f"scenes.train_count={args.scenes}"])
    begin = time.perf_counter()
    env = world.make_env(cfg)
    actor = Actor(env, cfg.agent)
    key = jax.random.PRNGKey(0)
    env_params = world.episode_params(env, world.scene_bank(cfg, "train"), cfg.pool.kind, cfg.pool.size, 0)
    progress(f"scenes and a pool of {cfg.pool.size} episodes ready", begin, "bench_pieces")
    variables = job_lib.fresh_policy(cfg, key)
    loc_variables = job_lib.fresh_loc(actor, cfg, key)
    progress("variables ready; building the pieces", begin, "bench_pieces")
    for name, (fn, fn_args, items) in pieces(actor, cfg, env_params, variables, loc_variables, key,
                                             args.panoramas, args.envs).items():
        progress(f"{name}: {items} items", begin, "bench_pieces")
        if args.cost:
            print(json.dumps({"piece": name, "device": jax.devices()[0].device_kind, "items": items,
                              **cost_per_item(fn, fn_args, items)}), flush=True)
            continue
        compile_s, seconds, _ = timed(fn, fn_args, args.repeats)
        print(json.dumps({
            "piece": name, "device": jax.devices()[0].device_kind, "items": items, "seconds": seconds,
            "us_per_item": 1e6 * seconds / items, "items_per_s": items / seconds, "compile_s": compile_s,
            "height": cfg.env.panorama.height, "width": cfg.env.panorama.width, "compute_dtype": cfg.agent.compute_dtype,
        }), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
