"""End-to-end training throughput (rollout + PPO update) in env-steps/s, one JSON line per run.

    python -m tools.bench_train --config configs/memonav.yaml --devices 1 --updates 5
    python -m tools.bench_train --config configs/quick.yaml --updates 2      # CPU smoke run

The global env count is `ppo.num_envs × devices` unless --num-envs is given (so per-device work
stays fixed as devices are added).  The update is compiled and run once before timing.

FLOPs: XLA's cost analysis of the whole update counts each loop body once (the rollout scan, the
epochs, the minibatches and the replay scan all run many times), so `xla_cost_tflop_per_update`
is a lower bound by orders of magnitude.  `model_gflop_per_env_step` instead adds up the cost
analysis of each piece of an env-step compiled alone (`bench_pieces.ppo_gflop_per_env_step`), and
`bf16_peak_share` divides the FLOP/s that gives by the device's dense bf16 peak (H100/H200 SXM:
989 TFLOP/s).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from tools import bench_pieces

PEAK_BF16 = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/memonav.yaml")
    p.add_argument("--devices", type=int, default=1, help="devices of the data mesh (0 = all)")
    p.add_argument("--num-envs", type=int, help="global env count (default: ppo.num_envs × devices)")
    p.add_argument("--updates", type=int, default=3, help="timed updates")
    p.add_argument("--scenes", type=int, default=16, help="training scenes in the bank")
    p.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. agent.compute_dtype=bfloat16")
    args = p.parse_args(argv)
    for name in ("updates", "scenes"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.num_envs is not None and args.num_envs < 1:
        p.error(f"--num-envs must be >= 1, got {args.num_envs}")
    return args


def progress(message: str, start: float) -> None:
    bench_pieces.progress(message, start, "bench_train")


def peak_for(device) -> float | None:
    kind = getattr(device, "device_kind", "")
    return next((v for k, v in PEAK_BF16.items() if k in kind), None)


def model_gflop_per_env_step(actor, cfg, env_params, variables, loc_variables, key, batch: int = 8) -> float:
    """GFLOP of one PPO env-step at `cfg`'s sizes, from the pieces compiled alone on `batch` items."""
    pieces = bench_pieces.pieces(actor, cfg, env_params, variables, loc_variables, key, batch, batch)
    gflop = {name: bench_pieces.cost_per_item(fn, fn_args, items)["gflop_per_item"]
             for name, (fn, fn_args, items) in pieces.items()}
    return bench_pieces.ppo_gflop_per_env_step(gflop, cfg.ppo.epochs, cfg.ppo.remat)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import jax

    from memonav_jax import configlib, parallel, world
    from memonav_jax.acting.actor import Actor
    from memonav_jax.config import load_config
    from memonav_jax.train import job as job_lib
    from memonav_jax.train import ppo
    from memonav_jax.train.state import new_train_state

    begin = time.perf_counter()
    try:
        cfg = load_config(args.config, args.overrides)
        mesh = parallel.make_mesh(args.devices)
        num_envs = args.num_envs or cfg.ppo.num_envs * mesh.size
        cfg = configlib.apply_overrides(cfg, [f"ppo.num_envs={num_envs}", f"scenes.train_count={args.scenes}"])
        parallel.check_divisible(num_envs, mesh)
    except (configlib.ConfigError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    env = world.make_env(cfg)
    actor = Actor(env, cfg.agent, mesh=mesh if mesh.size > 1 else None)
    key = jax.random.PRNGKey(0)
    bank = world.scene_bank(cfg, "train")
    params = parallel.replicate(world.episode_params(env, bank, cfg.pool.kind, cfg.pool.size, 0), mesh)
    variables = job_lib.fresh_policy(cfg, key)
    state = parallel.replicate(new_train_state(variables, job_lib.fresh_loc(actor, cfg, key),
                                               ppo.ppo_optimizer(cfg.ppo), key), mesh)
    carry = jax.jit(actor.initial_carry, static_argnums=2)(params, key, num_envs)
    carry = parallel.shard_envs(carry, mesh)
    update = jax.jit(lambda p, s, c: ppo.ppo_update(actor, cfg.ppo, p, s, c))
    progress(f"scenes, pool and state ready ({num_envs} envs); compiling the update", begin)
    t0 = time.perf_counter()
    compiled = update.lower(params, state, carry).compile()
    compile_s = time.perf_counter() - t0
    progress(f"compiled in {compile_s:.1f} s; warm-up update", begin)
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", 0.0)) if cost else 0.0
    state, carry, _ = compiled(params, state, carry)
    jax.block_until_ready(state.params)
    t0 = time.perf_counter()
    for i in range(args.updates):
        state, carry, metrics = compiled(params, state, carry)
        jax.block_until_ready(state.params)
        progress(f"timed update {i + 1}/{args.updates}: {(time.perf_counter() - t0) / (i + 1):.2f} s/update", begin)
    seconds = (time.perf_counter() - t0) / args.updates
    steps = num_envs * cfg.ppo.rollout_len
    peak = peak_for(jax.devices()[0])
    model_gflop = model_gflop_per_env_step(actor, cfg, params, variables, state.loc_variables, key)
    progress(f"model FLOPs: {model_gflop:.2f} GFLOP per env-step", begin)
    record = {
        "device": jax.devices()[0].device_kind, "devices": mesh.size, "num_envs": num_envs,
        "rollout_len": cfg.ppo.rollout_len, "epochs": cfg.ppo.epochs, "minibatches": cfg.ppo.minibatches,
        "height": cfg.env.panorama.height, "width": cfg.env.panorama.width, "capacity": cfg.agent.capacity,
        "variant": cfg.agent.variant, "compute_dtype": cfg.agent.compute_dtype,
        "seconds_per_update": seconds, "env_steps_per_s": steps / seconds, "compile_s": compile_s,
        "xla_cost_tflop_per_update": flops / 1e12, "model_gflop_per_env_step": model_gflop,
        "model_tflop_per_s": model_gflop * steps / seconds / 1e3,
        "bf16_peak_share": (model_gflop * 1e9 * steps / seconds / (peak * mesh.size)) if peak else None,
    }
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
