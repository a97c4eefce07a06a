"""Where a training update spends its time: each part of one BC and one PPO update timed alone.

    python -m tools.bench_parts --config configs/memonav.yaml agent.compute_dtype=bfloat16
    python -m tools.bench_parts --config configs/quick.yaml --repeats 1          # CPU smoke run

One JSON line per part (single device), with its seconds per call, its share of its stage's
whole update and env-steps/s for the whole update:
  bc/expert_segment    the expert acting clip_len steps in bc.num_envs envs (motion, render, F_loc)
  bc/replay_forward    the teacher-forced replay of that clip, no gradient
  bc/replay_grad       the BC loss gradient (replay forward + backward, rematerialised)
  bc/update            the whole `bc.bc_update`
  ppo/policy_segment   the rollout of rollout_len steps in ppo.num_envs envs
  ppo/minibatch_grad   one minibatch's PPO loss gradient
  ppo/update           the whole `ppo.ppo_update` (rollout, GAE, epochs × minibatches)
Each part is compiled and run once before `--repeats` timed calls.
"""

from __future__ import annotations

import argparse
import json
import sys

from memonav_jax.cli import entry_point, parse_with_overrides, refusing
from tools.timing import timed

STAGES = ("bc", "ppo")


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/memonav.yaml")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per part")
    p.add_argument("--scenes", type=int, default=16, help="training scenes in the bank")
    p.add_argument("--stages", default="bc,ppo", help="comma-separated stages to time: bc, ppo or bc,ppo")
    p.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. agent.compute_dtype=bfloat16")
    args = parse_with_overrides(p, argv)
    if args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    args.stages = args.stages.split(",")
    unknown = [s for s in args.stages if s not in STAGES]
    if unknown:
        p.error(f"--stages: unknown stage(s) {unknown}; choose from {','.join(STAGES)}")
    return args


def bc_parts(actor, cfg, params, state, key):
    """{part: fn} and their shared args for one BC update."""
    import jax

    from memonav_jax.agent import policy
    from memonav_jax.train import bc

    bcfg = cfg.bc
    env_state = jax.jit(actor.reset, static_argnums=2)(params, key, bcfg.num_envs)
    start = policy.initial_agent_state(actor.cfg, bcfg.num_envs)
    _, records, _ = jax.jit(lambda p, s, e: actor.expert_segment(s.loc_variables, p, e, bcfg.clip_len))(
        params, state, env_state)
    grad = jax.grad(bc.bc_loss, has_aux=True)
    streams = jax.jit(lambda p, k: bc.initial_streams(actor, bcfg, p, k))(params, key)
    return {
        "bc/expert_segment": (lambda p, s, e: actor.expert_segment(s.loc_variables, p, e, bcfg.clip_len), (params, state, env_state)),
        "bc/replay_forward": (lambda p, s, r: actor.replay(s.variables, p, start, r, key, train=True), (params, state, records)),
        "bc/replay_grad": (lambda p, s, r: grad(s.params, s, actor, bcfg, p, start, r, key), (params, state, records)),
        "bc/update": (lambda p, s, c: bc.bc_update(actor, bcfg, p, s, c), (params, state, streams)),
    }, bcfg.num_envs * bcfg.clip_len


def ppo_parts(actor, cfg, params, state, key):
    """{part: fn} and their shared args for one PPO update."""
    import jax
    import jax.numpy as jnp

    from memonav_jax.train import ppo

    pcfg = cfg.ppo
    carry = jax.jit(actor.initial_carry, static_argnums=2)(params, key, pcfg.num_envs)
    segment = lambda p, s, c: actor.policy_segment(s.variables, s.loc_variables, p, c, key, pcfg.rollout_len)
    _, records, _, _ = jax.jit(segment)(params, state, carry)
    size = pcfg.num_envs // pcfg.minibatches
    mb = jax.tree_util.tree_map(lambda x: x[:, :size], records)
    mb_start = jax.tree_util.tree_map(lambda x: x[:size], carry.agent_state)
    adv = jnp.zeros(mb.reward.shape)
    grad = jax.grad(ppo.ppo_loss, has_aux=True)
    return {
        "ppo/policy_segment": (segment, (params, state, carry)),
        "ppo/minibatch_grad": (lambda p, s, r: grad(s.params, s, actor, pcfg, p, mb_start, r, adv, adv, key), (params, state, mb)),
        "ppo/update": (lambda p, s, c: ppo.ppo_update(actor, pcfg, p, s, c), (params, state, carry)),
    }, pcfg.num_envs * pcfg.rollout_len


@entry_point
def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import jax

    from memonav_jax import configlib, world
    from memonav_jax.acting.actor import Actor
    from memonav_jax.config import load_config
    from memonav_jax.train import job as job_lib
    from memonav_jax.train import ppo
    from memonav_jax.train.state import new_train_state

    with refusing(configlib.ConfigError):
        cfg = load_config(args.config, args.overrides + [f"scenes.train_count={args.scenes}"])
    env = world.make_env(cfg)
    actor = Actor(env, cfg.agent)
    key = jax.random.PRNGKey(0)
    params = world.episode_params(env, world.scene_bank(cfg, "train"), cfg.pool.kind, cfg.pool.size, 0)
    state = new_train_state(job_lib.fresh_policy(cfg, key), job_lib.fresh_loc(actor, cfg, key),
                            ppo.ppo_optimizer(cfg.ppo), key)
    builders = {"bc": bc_parts, "ppo": ppo_parts}
    for stage in args.stages:
        parts, steps = builders[stage](actor, cfg, params, state, key)
        results = {name: timed(fn, fn_args, args.repeats)[:2] for name, (fn, fn_args) in parts.items()}
        whole = results[f"{stage}/update"][1]
        for name, (compile_s, seconds) in results.items():
            print(json.dumps({
                "part": name, "device": jax.devices()[0].device_kind, "seconds": seconds, "compile_s": compile_s,
                "share_of_update": seconds / whole, "update_env_steps_per_s": steps / whole,
                "height": cfg.env.panorama.height, "width": cfg.env.panorama.width,
                "compute_dtype": cfg.agent.compute_dtype,
            }), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
