"""End-to-end training throughput of one stage (BC, DAgger or PPO) in env-steps/s, one JSON line per run.

    python -m tools.bench_train --config configs/memonav.yaml --stage ppo --updates 5
    python -m tools.bench_train --config configs/memonav.yaml --stage bc --replay scan
    python -m tools.bench_train --config configs/memonav.yaml --stage dagger
    python -m tools.bench_train --config configs/quick.yaml --updates 1      # CPU smoke run

--replay auto takes the replay the config implies (`acting.replay.replay_mode`), scan forces the
step-by-step replay, parallel refuses a config where the parallel replay is not exact.  The global
env count is `<stage>.num_envs × devices` unless --num-envs is given (so per-device work stays fixed
as devices are added).  `first_update_s` is the first update's wall time, compilation included (`compile_s`, of which
`lower_s` traces and lowers the update to `stablehlo_lines` lines of StableHLO, a measure of the
program XLA compiles);
the update is then timed over --updates calls.  `peak_bytes` is the device's peak memory in use
(None where the backend keeps no statistics, e.g. CPU).

FLOPs: XLA's cost analysis of the whole update counts each loop body once, so
`xla_cost_tflop_per_update` is a lower bound by orders of magnitude.  `model_gflop_per_env_step`
adds up the cost analysis of each piece of an env-step compiled alone (`bench_pieces`); it counts
the model's arithmetic, the same for either replay.  `bf16_peak_share` divides the FLOP/s that
gives by the device's dense bf16 peak (H100/H200 SXM: 989 TFLOP/s).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from memonav_jax.cli import entry_point, parse_with_overrides, refusing
from tools import bench_pieces
from tools.timing import progress as timing_progress

STAGES = ("bc", "dagger", "ppo")
REPLAYS = ("auto", "parallel", "scan")
PEAK_BF16 = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/memonav.yaml")
    p.add_argument("--stage", choices=STAGES, default="ppo", help="the training stage whose update is timed")
    p.add_argument("--replay", choices=REPLAYS, default="auto", help="the replay that carries the gradients")
    p.add_argument("--devices", type=int, default=1, help="devices of the data mesh (0 = all)")
    p.add_argument("--num-envs", type=int, help="global env count (default: <stage>.num_envs × devices)")
    p.add_argument("--updates", type=int, default=3, help="timed updates")
    p.add_argument("--scenes", type=int, default=16, help="training scenes in the bank")
    p.add_argument("--no-flops", action="store_true",
                   help="skip the per-piece FLOP count (it compiles each piece; the rate is measured either way)")
    p.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. agent.compute_dtype=bfloat16")
    args = parse_with_overrides(p, argv)
    for name in ("updates", "scenes"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.num_envs is not None and args.num_envs < 1:
        p.error(f"--num-envs must be >= 1, got {args.num_envs}")
    return args


def progress(message: str, start: float) -> None:
    timing_progress(message, start, "bench_train")


def peak_for(device) -> float | None:
    kind = getattr(device, "device_kind", "")
    return next((v for k, v in PEAK_BF16.items() if k in kind), None)


def piece_gflop(actor, cfg, env_params, variables, loc_variables, key, batch: int = 8) -> dict[str, float]:
    """GFLOP per item of each piece of an env-step at `cfg`'s sizes, compiled alone on `batch` items."""
    pieces = bench_pieces.pieces(actor, cfg, env_params, variables, loc_variables, key, batch, batch)
    return {name: bench_pieces.cost_per_item(fn, fn_args, items)["gflop_per_item"]
            for name, (fn, fn_args, items) in pieces.items()}


def bc_gflop_per_env_step(gflop: dict[str, float]) -> float:
    """Model GFLOP of one BC env-step: the expert's step rendered once for F_loc, then the replay
    (render, F_vis and the agent step with gradients, their forwards again when rematerialised)."""
    expert = gflop["render"] + gflop["f_loc"]
    replay = 2 * gflop["render"] + gflop["f_vis_grad"] + gflop["f_vis_forward"] + gflop["agent_grad"] + gflop["agent_forward"]
    return expert + replay


def model_gflop_per_env_step(stage: str, actor, cfg, params, state, key) -> float:
    """Model GFLOP of one env-step of `stage`, from the pieces compiled alone."""
    gflop = piece_gflop(actor, cfg, params, state.variables, state.loc_variables, key)
    if stage == "bc":
        return bc_gflop_per_env_step(gflop)
    if stage == "dagger":  # PPO's rollout (the expert's labels cost no model FLOPs), one replay pass
        return bench_pieces.ppo_gflop_per_env_step(gflop, 1, cfg.dagger.remat)
    return bench_pieces.ppo_gflop_per_env_step(gflop, cfg.ppo.epochs, cfg.ppo.remat)


def peak_bytes() -> int | None:
    """Peak bytes in use on the first local device, or None where the backend keeps no statistics."""
    import jax

    stats = jax.local_devices()[0].memory_stats()
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


def stage_setup(stage: str, actor, cfg, params, key, mesh):
    """-> (update(params, state, carry) -> (state, carry, metrics), state, carry, env-steps per update)."""
    import jax

    from memonav_jax import parallel
    from memonav_jax.train import bc, dagger, ppo
    from memonav_jax.train.job import fresh_loc, fresh_policy
    from memonav_jax.train.state import new_train_state

    variables, loc_variables = fresh_policy(cfg, key), fresh_loc(actor, cfg, key)
    if stage == "ppo":
        state = new_train_state(variables, loc_variables, ppo.ppo_optimizer(cfg.ppo), key)
        carry = jax.jit(actor.initial_carry, static_argnums=2)(params, key, cfg.ppo.num_envs)
        update = lambda p, s, c: ppo.ppo_update(actor, cfg.ppo, p, s, c)
        steps = cfg.ppo.num_envs * cfg.ppo.rollout_len
    elif stage == "dagger":
        state = new_train_state(variables, loc_variables, dagger.dagger_optimizer(cfg.dagger), key)
        carry = jax.jit(actor.initial_carry, static_argnums=2)(params, key, cfg.dagger.num_envs)
        update = lambda p, s, c: dagger.dagger_update(actor, cfg.dagger, p, s, c)
        steps = cfg.dagger.num_envs * cfg.dagger.rollout_len
    else:
        state = new_train_state(variables, loc_variables, bc.bc_optimizer(cfg.bc), key)
        carry = jax.jit(lambda p, k: bc.initial_streams(actor, cfg.bc, p, k))(params, key)
        update = lambda p, s, c: bc.bc_update(actor, cfg.bc, p, s, c)
        steps = cfg.bc.num_envs * cfg.bc.clip_len
    return update, state, parallel.shard_envs(carry, mesh), steps


def configured(args):
    """The config of the run (stage env count, replay choice) and its mesh; ValueError on bad input."""
    from memonav_jax import configlib, parallel
    from memonav_jax.acting.replay import replay_mode
    from memonav_jax.config import load_config

    cfg = load_config(args.config, args.overrides)
    mesh = parallel.make_mesh(args.devices)
    num_envs = args.num_envs or getattr(cfg, args.stage).num_envs * mesh.size
    replay = "scan" if args.replay == "scan" else "auto"
    cfg = configlib.apply_overrides(cfg, [f"{args.stage}.num_envs={num_envs}", f"scenes.train_count={args.scenes}",
                                          f"agent.replay={replay}"])
    parallel.check_divisible(num_envs, mesh)
    if args.replay == "parallel" and replay_mode(cfg.agent, train=True) != "parallel":
        raise ValueError(f"--replay parallel: this config takes the scan replay (agent.ltm={cfg.agent.ltm!r}, "
                         f"train_forgetting={cfg.agent.train_forgetting}); use --replay auto or scan.")
    return cfg, mesh


@entry_point
def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import jax

    from memonav_jax import configlib, parallel, world
    from memonav_jax.acting.actor import Actor
    from memonav_jax.acting.replay import replay_mode

    begin = time.perf_counter()
    with refusing(configlib.ConfigError, ValueError):
        cfg, mesh = configured(args)
    env = world.make_env(cfg)
    actor = Actor(env, cfg.agent, mesh=mesh if mesh.size > 1 else None)
    key = jax.random.PRNGKey(0)
    params = parallel.replicate(world.episode_params(env, world.scene_bank(cfg, "train"), cfg.pool.kind,
                                                     cfg.pool.size, 0), mesh)
    update, state, carry, steps = stage_setup(args.stage, actor, cfg, params, key, mesh)
    state = parallel.replicate(state, mesh)
    mode = replay_mode(cfg.agent, train=True)
    progress(f"{args.stage}: scenes, pool and state ready ({steps} env-steps per update, {mode} replay); "
             "compiling the update", begin)
    t0 = time.perf_counter()
    lowered = jax.jit(update).lower(params, state, carry)
    lower_s = time.perf_counter() - t0
    stablehlo_lines = lowered.as_text().count("\n")
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    progress(f"traced and lowered in {lower_s:.1f} s ({stablehlo_lines:,} StableHLO lines); "
             f"compiled in {compile_s:.1f} s; first update", begin)
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", 0.0)) if cost else 0.0
    state, carry, _ = compiled(params, state, carry)
    jax.block_until_ready(state.params)
    first_update_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(args.updates):
        state, carry, _ = compiled(params, state, carry)
        jax.block_until_ready(state.params)
        progress(f"timed update {i + 1}/{args.updates}: {(time.perf_counter() - t0) / (i + 1):.2f} s/update", begin)
    seconds = (time.perf_counter() - t0) / args.updates
    memory = peak_bytes()
    progress(f"{steps / seconds:,.0f} env-steps/s; first update {first_update_s:.1f} s (compile {compile_s:.1f} s)",
             begin)
    model_gflop = None if args.no_flops else model_gflop_per_env_step(args.stage, actor, cfg, params, state, key)
    if model_gflop:
        progress(f"model FLOPs: {model_gflop:.2f} GFLOP per env-step", begin)
    peak = peak_for(jax.devices()[0])
    stage_cfg = getattr(cfg, args.stage)
    record = {
        "stage": args.stage, "replay": mode, "device": jax.devices()[0].device_kind, "devices": mesh.size,
        "num_envs": stage_cfg.num_envs, "env_steps_per_update": steps,
        "height": cfg.env.panorama.height, "width": cfg.env.panorama.width, "capacity": cfg.agent.capacity,
        "variant": cfg.agent.variant, "compute_dtype": cfg.agent.compute_dtype,
        "seconds_per_update": seconds, "env_steps_per_s": steps / seconds, "compile_s": compile_s,
        "lower_s": lower_s, "stablehlo_lines": stablehlo_lines,
        "first_update_s": first_update_s, "peak_bytes": memory,
        "xla_cost_tflop_per_update": flops / 1e12, "model_gflop_per_env_step": model_gflop,
        "model_tflop_per_s": model_gflop * steps / seconds / 1e3 if model_gflop else None,
        "bf16_peak_share": (model_gflop * 1e9 * steps / seconds / (peak * mesh.size)) if peak and model_gflop else None,
    }
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
