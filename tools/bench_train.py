"""End-to-end training throughput of BC, DAgger or PPO updates in env-steps/s, one JSON line per case.

    python -m tools.bench_train --config configs/memonav.yaml --stage ppo --updates 5
    python -m tools.bench_train --config configs/memonav.yaml --stage bc --replay parallel scan
    python -m tools.bench_train --config configs/memonav.yaml --stage bc dagger ppo
    python -m tools.bench_train --config configs/quick.yaml --updates 1      # CPU smoke run

Each (stage, replay) pair of --stage × --replay is a case.  The scenes and the episode pool are built
once; the updates are lowered in turn and compiled at once on host threads (on a CPU backend one after
another), then timed one case after the other, so a baseline (`--replay scan`) is measured in the same process as the fast path.
--one-at-a-time lowers, compiles and times each case before the next.
--replay auto takes the replay the config implies (`acting.replay.replay_mode`), scan forces the
step-by-step replay, parallel refuses a config where the parallel replay is not exact.  The global
env count is `<stage>.num_envs × devices` unless --num-envs is given (so per-device work stays fixed
as devices are added).  `first_update_s` is what a run of the case alone pays before its first
update is done: `lower_s` (tracing and lowering to `stablehlo_lines` lines of StableHLO, a measure
of the program XLA compiles) + `compile_s` (its own compilation) + the first call;
`compiled_together_ready_s` is when its executable was ready with every case compiling at once.
The update is then timed over --updates calls.  `update_memory_bytes` is what XLA's memory analysis
of the compiled update counts (arguments, outputs, temporaries); `peak_bytes` the device's peak
memory in use in the process so far, the cases timed before included (None where the backend keeps
no statistics, e.g. CPU).  Each line is printed as soon as its case is timed.

FLOPs: XLA's cost analysis of the whole update counts each loop body once, so
`xla_cost_tflop_per_update` is a lower bound by orders of magnitude.  `model_gflop_per_env_step`
adds up the cost analysis of each piece of an env-step compiled alone (`bench_pieces`) by the host's CPU
backend, before the updates compile; it counts
the model's arithmetic, the same for either replay.  `bf16_peak_share` divides the FLOP/s that
gives by the device's dense bf16 peak (H100/H200 SXM: 989 TFLOP/s).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from typing import Any

from memonav_jax.cli import entry_point, parse_with_overrides, refusing
from tools import bench_pieces
from tools.timing import progress as timing_progress

STAGES = ("bc", "dagger", "ppo")
REPLAYS = ("auto", "parallel", "scan")
PEAK_BF16 = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/memonav.yaml")
    p.add_argument("--stage", nargs="+", choices=STAGES, default=["ppo"],
                   help="the training stage(s) whose update is timed; one JSON line per stage and replay")
    p.add_argument("--replay", nargs="+", choices=REPLAYS, default=["auto"],
                   help="the replay(s) that carry the gradients, e.g. --replay parallel scan")
    p.add_argument("--devices", type=int, default=1, help="devices of the data mesh (0 = all)")
    p.add_argument("--num-envs", type=int, help="global env count (default: <stage>.num_envs × devices)")
    p.add_argument("--updates", type=int, default=3, help="timed updates")
    p.add_argument("--scenes", type=int, default=16, help="training scenes in the bank")
    p.add_argument("--pool-size", type=int, default=512,
                   help="episodes in the pool the envs draw from (the rate does not depend on it; its goal "
                        "panoramas are rendered at start-up)")
    p.add_argument("--no-flops", action="store_true",
                   help="skip the per-piece FLOP count (each piece compiled on the host CPU; the rate is measured either way)")
    p.add_argument("--lower-only", action="store_true",
                   help="only trace and lower each case and print its StableHLO line count (the size of the "
                        "program XLA would compile); no compile, no timing")
    p.add_argument("--one-at-a-time", action="store_true",
                   help="lower, compile and time each case before the next (each case's line is out before the "
                        "next compiles, and no compile shares the host with another)")
    p.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. agent.compute_dtype=bfloat16")
    args = parse_with_overrides(p, argv)
    for name in ("updates", "scenes", "pool_size"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.num_envs is not None and args.num_envs < 1:
        p.error(f"--num-envs must be >= 1, got {args.num_envs}")
    return args


def progress(message: str, start: float) -> None:
    timing_progress(message, start, "bench_train")


def peak_for(device) -> float | None:
    kind = getattr(device, "device_kind", "")
    return next((v for k, v in PEAK_BF16.items() if k in kind), None)


def piece_gflop(actor, cfg, env_params, variables, loc_variables, key, batch: int = 8) -> dict[str, float]:
    """GFLOP per item of each piece of an env-step at `cfg`'s sizes, compiled alone on `batch` items
    by the host's CPU backend where JAX has one: the count of docs/PERFORMANCE.md's per-piece table,
    in seconds where an accelerator compiles each piece for minutes."""
    import jax

    device = host_cpu() or jax.devices()[0]
    with jax.default_device(device):
        env_params, variables, loc_variables, key = jax.device_put((env_params, variables, loc_variables, key), device)
        pieces = bench_pieces.pieces(actor, cfg, env_params, variables, loc_variables, key, batch, batch)
        return {name: bench_pieces.cost_per_item(fn, fn_args, items)["gflop_per_item"]
                for name, (fn, fn_args, items) in pieces.items()}


def host_cpu():
    """The first CPU device, or None where JAX started no CPU backend (e.g. JAX_PLATFORMS=cuda)."""
    import jax

    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


def bc_gflop_per_env_step(gflop: dict[str, float], train_vis: bool = True) -> float:
    """Model GFLOP of one BC env-step: the expert's step rendered once for F_loc, then the replay
    (render, F_vis and the agent step with gradients, their forwards again when rematerialised).
    train_vis False (a frozen F_vis, `vis_lr_scale` 0): F_vis runs forward once, without backward."""
    expert = gflop["render"] + gflop["f_loc"]
    vis = gflop["f_vis_grad"] + gflop["f_vis_forward"] if train_vis else gflop["f_vis_forward"]
    replay = 2 * gflop["render"] + vis + gflop["agent_grad"] + gflop["agent_forward"]
    return expert + replay


def model_gflop_per_env_step(stage: str, actor, cfg, params, state, key) -> float:
    """Model GFLOP of one env-step of `stage`, from the pieces compiled alone."""
    gflop = piece_gflop(actor, cfg, params, state.variables, state.loc_variables, key)
    train_vis = getattr(cfg, stage).vis_lr_scale > 0
    if stage == "bc":
        return bc_gflop_per_env_step(gflop, train_vis)
    if stage == "dagger":  # PPO's rollout (the expert's labels cost no model FLOPs), one replay pass
        return bench_pieces.ppo_gflop_per_env_step(gflop, 1, cfg.dagger.remat, train_vis)
    return bench_pieces.ppo_gflop_per_env_step(gflop, cfg.ppo.epochs, cfg.ppo.remat, train_vis)


def peak_bytes() -> int | None:
    """Peak bytes in use on the first local device, or None where the backend keeps no statistics."""
    import jax

    stats = jax.local_devices()[0].memory_stats()
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


def stage_setup(stage: str, actor, cfg, params, key, mesh):
    """-> (update(params, state, carry) -> (state, carry, metrics), state, carry, env-steps per update)."""
    import jax

    from memonav_jax import parallel
    from memonav_jax.config import env_steps_per_update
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
        carry = jax.jit(lambda p, k: dagger.initial_carry(actor, cfg.dagger, p, k))(params, key)
        update = lambda p, s, c: dagger.dagger_update(actor, cfg.dagger, p, s, c)
        steps = env_steps_per_update(cfg, "dagger")
    else:
        state = new_train_state(variables, loc_variables, bc.bc_optimizer(cfg.bc), key)
        carry = jax.jit(lambda p, k: bc.initial_streams(actor, cfg.bc, p, k))(params, key)
        update = lambda p, s, c: bc.bc_update(actor, cfg.bc, p, s, c)
        steps = cfg.bc.num_envs * cfg.bc.clip_len
    return update, state, parallel.shard_envs(carry, mesh), steps


def configured(args, stage: str, replay: str):
    """The config of one timed case (stage env count, replay choice) and its mesh; ValueError on bad input."""
    from memonav_jax import configlib, parallel
    from memonav_jax.acting.replay import replay_mode
    from memonav_jax.config import load_config

    cfg = load_config(args.config, args.overrides)
    mesh = parallel.make_mesh(args.devices)
    num_envs = args.num_envs or getattr(cfg, stage).num_envs * mesh.size
    cfg = configlib.apply_overrides(cfg, [f"{stage}.num_envs={num_envs}", f"scenes.train_count={args.scenes}",
                                          f"agent.replay={'scan' if replay == 'scan' else 'auto'}"])
    parallel.check_divisible(num_envs, mesh)
    if replay == "parallel" and replay_mode(cfg.agent, train=True) != "parallel":
        raise ValueError(f"--replay parallel: this config takes the scan replay (agent.ltm={cfg.agent.ltm!r}, "
                         f"train_forgetting={cfg.agent.train_forgetting}); use --replay auto or scan.")
    return cfg, mesh


@dataclasses.dataclass
class Case:
    """One timed update: a stage with its replay, its config, and the update's inputs."""

    stage: str
    cfg: Any
    mesh: Any
    actor: Any
    update: Callable
    state: Any
    carry: Any
    steps: int  # env-steps per update

    @property
    def name(self) -> str:
        from memonav_jax.acting.replay import replay_mode

        return f"{self.stage} ({replay_mode(self.cfg.agent, train=True)} replay)"


def new_case(stage: str, cfg, mesh, env, params, key) -> Case:
    """The actor, train state and carry of `stage` under `cfg`, on `mesh`."""
    from memonav_jax import parallel
    from memonav_jax.acting.actor import Actor

    actor = Actor(env, cfg.agent, mesh=mesh if mesh.size > 1 else None)
    update, state, carry, steps = stage_setup(stage, actor, cfg, params, key, mesh)
    return Case(stage, cfg, mesh, actor, update, parallel.replicate(state, mesh), carry, steps)


def update_memory_bytes(compiled) -> int | None:
    """Device bytes the compiled update needs (arguments + outputs + temporaries - aliased), or None."""
    stats = compiled.memory_analysis()
    if stats is None:
        return None
    return int(stats.temp_size_in_bytes + stats.argument_size_in_bytes + stats.output_size_in_bytes
               - stats.alias_size_in_bytes)


def lower_cases(cases: list[Case], params, begin: float) -> list[dict]:
    """Traces and lowers each case's update in turn -> per case {lowered, lower_s, stablehlo_lines}."""
    import jax

    built = []
    for case in cases:
        t = time.perf_counter()
        lowered = jax.jit(case.update).lower(params, case.state, case.carry)
        built.append({"lowered": lowered, "lower_s": time.perf_counter() - t,
                      "stablehlo_lines": lowered.as_text().count("\n")})
        progress(f"{case.name}: traced and lowered in {built[-1]['lower_s']:.1f} s "
                 f"({built[-1]['stablehlo_lines']:,} StableHLO lines)", begin)
    return built


def lower_and_compile(cases: list[Case], params, begin: float) -> list[dict]:
    """Lowers each case's update in turn, then compiles them all at once on host threads (XLA
    compiles outside the GIL), so N cases cost about one compile of wall time, not N (on a CPU
    backend they compile one after another).

    -> per case {compiled, lower_s, compile_s (its own compile), stablehlo_lines, ready_s (since
    lowering began, until its executable was ready)}.
    """
    import jax

    t0 = time.perf_counter()
    built = lower_cases(cases, params, begin)

    def compile_one(i: int) -> int:
        t = time.perf_counter()
        built[i]["compiled"] = built[i].pop("lowered").compile()
        built[i]["compile_s"] = time.perf_counter() - t
        built[i]["ready_s"] = time.perf_counter() - t0
        progress(f"{cases[i].name}: compiled in {built[i]['compile_s']:.1f} s", begin)
        return i

    # On a CPU backend one compile at a time: XLA's CPU compiler crashed (SIGSEGV) with a compile on one
    # thread and a persistent-cache write of another executable on a second.
    workers = 1 if jax.default_backend() == "cpu" else len(cases)
    progress(f"compiling {len(cases)} update(s) " + ("one after another" if workers == 1 else "at once"), begin)
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
        for future in concurrent.futures.as_completed([pool.submit(compile_one, i) for i in range(len(cases))]):
            future.result()
    return built


def time_case(case: Case, built: dict, params, updates: int, begin: float) -> dict:
    """Runs the compiled update once (the first update), then times `updates` more -> a record."""
    import jax

    compiled = built["compiled"]
    t0 = time.perf_counter()
    state, carry, _ = compiled(params, case.state, case.carry)
    jax.block_until_ready(state.params)
    first_call_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(updates):
        state, carry, _ = compiled(params, state, carry)
        jax.block_until_ready(state.params)
        progress(f"{case.name}: timed update {i + 1}/{updates}: {(time.perf_counter() - t0) / (i + 1):.2f} s/update",
                 begin)
    seconds = (time.perf_counter() - t0) / updates
    case.state = state
    progress(f"{case.name}: {case.steps / seconds:,.0f} env-steps/s", begin)
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    cfg, stage_cfg = case.cfg, getattr(case.cfg, case.stage)
    from memonav_jax.acting.replay import replay_mode

    return {
        "stage": case.stage, "replay": replay_mode(cfg.agent, train=True), "device": jax.devices()[0].device_kind,
        "devices": case.mesh.size, "num_envs": stage_cfg.num_envs, "env_steps_per_update": case.steps,
        "height": cfg.env.panorama.height, "width": cfg.env.panorama.width, "capacity": cfg.agent.capacity,
        "variant": cfg.agent.variant, "compute_dtype": cfg.agent.compute_dtype,
        "seconds_per_update": seconds, "env_steps_per_s": case.steps / seconds, "compile_s": built["compile_s"],
        "lower_s": built["lower_s"], "stablehlo_lines": built["stablehlo_lines"],
        "first_update_s": built["lower_s"] + built["compile_s"] + first_call_s,
        "compiled_together_ready_s": built["ready_s"], "update_memory_bytes": update_memory_bytes(compiled),
        "xla_cost_tflop_per_update": float(cost.get("flops", 0.0)) / 1e12 if cost else 0.0,
    }


def with_flops(record: dict, model_gflop: float | None, peak: float | None) -> dict:
    """`record` with the model's GFLOP per env-step, its TFLOP/s and its share of the bf16 peak."""
    rate = record["env_steps_per_s"]
    return {**record, "model_gflop_per_env_step": model_gflop,
            "model_tflop_per_s": model_gflop * rate / 1e3 if model_gflop else None,
            "bf16_peak_share": model_gflop * 1e9 * rate / (peak * record["devices"]) if peak and model_gflop else None}


@entry_point
def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import jax

    from memonav_jax import configlib, parallel, world
    from memonav_jax.acting.replay import replay_mode

    begin = time.perf_counter()
    with refusing(configlib.ConfigError, ValueError):
        configs = [(stage, *configured(args, stage, replay)) for stage in args.stage for replay in args.replay]
    cfg, mesh = configs[0][1], configs[0][2]
    env = world.make_env(cfg)
    key = jax.random.PRNGKey(0)
    params = parallel.replicate(world.episode_params(env, world.scene_bank(cfg, "train"), cfg.pool.kind,
                                                     args.pool_size, 0), mesh)
    cases = [new_case(stage, case_cfg, case_mesh, env, params, key) for stage, case_cfg, case_mesh in configs]
    for case in cases:
        progress(f"{case.name}: {case.steps} env-steps per update", begin)
    progress("scenes, pool and states ready", begin)
    if args.lower_only:
        for case, case_built in zip(cases, lower_cases(cases, params, begin)):
            print(json.dumps({"stage": case.stage, "replay": replay_mode(case.cfg.agent, train=True),
                              "num_envs": getattr(case.cfg, case.stage).num_envs, "env_steps_per_update": case.steps,
                              "lower_s": case_built["lower_s"], "stablehlo_lines": case_built["stablehlo_lines"]}),
                  flush=True)
        return 0
    # counted before the updates compile, so that a run cut short of its FLOP count loses no timing
    model_gflops = [None if args.no_flops else model_gflop_per_env_step(case.stage, case.actor, case.cfg, params,
                                                                        case.state, key) for case in cases]
    for case, model_gflop in zip(cases, model_gflops):
        if model_gflop:
            progress(f"{case.name}: model FLOPs {model_gflop:.2f} GFLOP per env-step", begin)
    built = [None] * len(cases) if args.one_at_a_time else lower_and_compile(cases, params, begin)
    peak = peak_for(jax.devices()[0])
    for case, case_built, model_gflop in zip(cases, built, model_gflops):  # each line printed once its case is timed
        case_built = case_built or lower_and_compile([case], params, begin)[0]
        record = time_case(case, case_built, params, args.updates, begin)
        print(json.dumps({**with_flops(record, model_gflop, peak), "peak_bytes": peak_bytes()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
