"""Throughput of one env step (MJX motion + one RGB-D panorama per env), per render backend.

Prints one JSON object per line as each finishes: keys backend, batch, height, width, boxes,
env_steps_per_s, seconds_per_step, ratio (env_steps_per_s over the naive baseline's, which is
timed first; null without it).  Lines:
  fast            motion (template physics) + fast box caster
  mjx             motion (template physics) + vmapped mjx.ray
  naive_baseline  motion with MuJoCo's default solver settings (timestep 0.002, 100 solver /
                  50 line-search iterations) and --baseline-substeps substeps + vmapped mjx.ray
  render:<v>      (with --variants) the fast renderer alone (cast + shade), variant <v>, no motion
  cast:<v>        (with --variants) the fast caster alone (hits, no shading), variant <v>
  motion          (with --variants) the motion alone
  full_env        the whole `NavEnv.step` (motion, reward and done rules, auto-reset from a pool of
                  1-goal hard episodes, one panorama + goal image per env); its `cost_vs_fast`
                  is the fast line's rate over its own (target on an H100: at most 1.3)

Smoke test on CPU:  python -m tools.bench_env --batch 8 --height 8 --width 32 --steps 2

Measured on one H100 (batch 4096, 64×252, 64 boxes, generated houses, fast variant "unrolled",
motion.move with 2 substeps): fast 12.8–14.3 ms a step = 286k–320k env-steps/s (two runs);
the renderer alone 9.7 ms (423k panoramas/s), of which the cast 8.0 ms and shading ~1.7 ms;
naive_baseline 595 ms a step = 6.9k env-steps/s (fast ≈ 42×).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from memonav_jax.env import mjx_model, motion, render
from memonav_jax.env.scenes import simple
from memonav_jax.env.scenes.scene import GRID_CELL, scene_at, stack_scenes
from tools.timing import best_seconds_per_step

MUJOCO_DEFAULT_PHYSICS = mjx_model.PhysicsOptions(timestep=0.002, iterations=100, ls_iterations=50, margin=0.0)


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=4096, help="envs stepped together (vmapped)")
    p.add_argument("--height", type=int, default=64, help="panorama rows")
    p.add_argument("--width", type=int, default=252, help="panorama columns")
    p.add_argument("--boxes", type=int, default=64, help="box slots per scene (floor, ceiling, walls, obstacles)")
    p.add_argument("--steps", type=int, default=20, help="timed steps per repeat")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats; the best is reported")
    p.add_argument("--scenes", type=int, default=8, help="distinct scenes the envs are spread over")
    p.add_argument("--backends", default="fast,mjx,naive_baseline,full_env", help="comma-separated lines to time")
    p.add_argument("--variants", default="", help="also time the fast caster alone, e.g. 'reduce,packed,unrolled'")
    p.add_argument("--mjx-chunk", type=int, default=128, help="envs per chunk of mjx.ray rendering (memory)")
    p.add_argument("--substeps", type=int, default=motion.MotionConfig().substeps,
                   help="physics substeps of a forward move (ours; default: MotionConfig's)")
    p.add_argument("--baseline-substeps", type=int, default=5,
                   help="physics substeps of the naive baseline (MuJoCo default solver settings)")
    p.add_argument("--log", default="", help="also append the JSON lines to this file")
    p.add_argument("--fast-variant", default="auto", choices=render.FAST_VARIANTS, help="fast caster variant")
    return p.parse_args(argv)


# ----------------------------------------------------------------------------- scenes


def obstacle_room(num_boxes: int, seed: int):
    """A 10 m × 10 m walled room with every free slot holding a random (often yawed) obstacle."""
    rng = np.random.default_rng(seed)
    count = num_boxes - 6  # floor, ceiling, four walls
    grid = int(np.ceil(np.sqrt(max(count, 1))))
    cells = rng.permutation(grid * grid)[:count]
    spacing = 9.0 / grid
    obstacles = [(0.5 + spacing * (c % grid + 0.5), 0.5 + spacing * (c // grid + 0.5),
                  rng.uniform(0.08, 0.3) * spacing, rng.uniform(0.08, 0.3) * spacing,
                  rng.choice([0.45, 0.8, 1.5, 2.6]), rng.uniform(-np.pi, np.pi)) for c in cells]
    return simple.box_room((10.0, 10.0), obstacles, num_boxes=num_boxes, scene_id=seed)


def make_scenes(count: int, num_boxes: int):
    """`count` scenes: generated houses when `memonav_jax.env.scenes` exists, else obstacle rooms."""
    try:
        from memonav_jax.env import scenes as houses
    except ImportError:
        houses = None
    if houses is None or num_boxes < getattr(houses, "MIN_NUM_BOXES", 0):
        return [obstacle_room(num_boxes, seed) for seed in range(count)]
    return [houses.generate_scene(seed, num_boxes) for seed in range(count)]


def start_poses(scenes, index, seed: int = 0):
    """(N, 3) float32 random poses at free cells of each env's scene."""
    rng = np.random.default_rng(seed)
    poses = []
    for k in np.asarray(index):
        cells = np.argwhere(np.asarray(scenes[k].free))
        i, j = cells[rng.integers(len(cells))]
        poses.append(((i + 0.5) * GRID_CELL, (j + 0.5) * GRID_CELL, rng.uniform(-np.pi, np.pi)))
    return jnp.asarray(np.array(poses, np.float32))


# ----------------------------------------------------------------------------- motion


def make_move(substeps: int):
    """move(model, pose (3,), action (), key) -> pose (3,): `motion.move` with `substeps` physics steps."""
    cfg = motion.MotionConfig(substeps=substeps)
    return lambda model, pose, action, key: motion.move(model, pose, action, key, cfg)


# ----------------------------------------------------------------------------- steps


def render_batch(scenes, models, poses, cfg, mjx_chunk, cast_only=False):
    """Panoramas of every env: (N, H, W, 3) uint8, (N, H, W, 1) float32 (cast_only: fast hits)."""
    if cast_only:
        return jax.vmap(lambda s, p: render.hit_fast(s, p, cfg))(scenes, poses)
    if cfg.backend == "fast":
        return jax.vmap(lambda s, p: render.render_panorama(s, p, cfg))(scenes, poses)
    one = lambda args: render.render_panorama(args[0], args[1], cfg, model=args[2])  # noqa: E731
    return jax.lax.map(one, (scenes, poses, models), batch_size=min(mjx_chunk, poses.shape[0]))


@functools.lru_cache(maxsize=None)
def motion_step(substeps: int):
    """Jitted (models, poses, key) -> (poses, key): one random action per env through `move`."""
    move = make_move(substeps)

    def step(models, poses, key):
        key, sub = jax.random.split(key)
        actions = jax.random.randint(sub, (poses.shape[0],), 1, 4)
        keys = jax.random.split(sub, poses.shape[0])
        return jax.vmap(move)(models, poses, actions, keys), key

    return jax.jit(step)


@functools.lru_cache(maxsize=None)
def render_step(cfg, mjx_chunk: int, cast_only: bool = False):
    """Jitted (scenes, models, poses) -> (rgb, depth) for every env."""
    return jax.jit(lambda scenes, models, poses: render_batch(scenes, models, poses, cfg, mjx_chunk, cast_only))


def make_step(cfg, substeps, mjx_chunk, with_motion=True, with_render=True, cast_only=False):
    """step(scenes, models, poses, key) -> (poses, key, obs): motion then render (either optional)."""
    move, draw = motion_step(substeps), render_step(cfg, mjx_chunk, cast_only)

    def step(scenes, models, poses, key):
        if with_motion:
            poses, key = move(models, poses, key)
        return poses, key, draw(scenes, models, poses) if with_render else poses

    return step


def time_step(step, scenes, models, poses, steps: int, repeats: int) -> float:
    """Best seconds per step over `repeats` runs of `steps` steps (after one compile/warm-up step)."""
    # committed inputs, like the step's outputs: mixing uncommitted and committed arrays recompiles
    scenes, models, poses, key = jax.device_put((scenes, models, poses, jax.random.PRNGKey(0)), jax.devices()[0])
    advance = lambda carry: step(scenes, models, carry[0], carry[1])
    return best_seconds_per_step(advance, (poses, key, None), steps, repeats)


def env_batch(args, physics):
    """(scenes, models, poses) per env for `args.batch` envs spread over `args.scenes` scenes."""
    scenes = make_scenes(args.scenes, args.boxes)
    index = np.arange(args.batch) % len(scenes)
    bank = jax.tree_util.tree_map(jnp.asarray, stack_scenes(scenes))
    _, template = mjx_model.put_template(args.boxes, physics)
    env_scenes = scene_at(bank, jnp.asarray(index))
    models = jax.vmap(mjx_model.scene_model, in_axes=(None, 0))(template, env_scenes)
    return env_scenes, models, start_poses(scenes, index)


def runs(args):
    """(label, physics, substeps, render config, with_motion, with_render, cast_only) for every line to time."""
    base = dict(height=args.height, width=args.width)
    fast = render.PanoramaConfig(**base, backend="fast", fast_variant=args.fast_variant)
    ray = render.PanoramaConfig(**base, backend="mjx")
    ours = mjx_model.PhysicsOptions()
    lines = {"fast": (ours, args.substeps, fast, True, True, False),
             "mjx": (ours, args.substeps, ray, True, True, False),
             "naive_baseline": (MUJOCO_DEFAULT_PHYSICS, args.baseline_substeps, ray, True, True, False)}
    names = [k for k in args.backends.split(",") if k in lines]
    names.sort(key=lambda k: k != "naive_baseline")  # the baseline first, so every later line has its ratio
    chosen = [(k, *lines[k]) for k in names]
    for v in filter(None, args.variants.split(",")):
        variant = render.PanoramaConfig(**base, fast_variant=v)
        chosen.append((f"render:{v}", ours, args.substeps, variant, False, True, False))
        chosen.append((f"cast:{v}", ours, args.substeps, variant, False, True, True))
    if args.variants:
        chosen.append(("motion", ours, args.substeps, fast, True, False, False))
    return chosen


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    unknown = set(filter(None, args.backends.split(","))) - {"fast", "mjx", "naive_baseline", "full_env"}
    if unknown:
        raise ValueError(f"unknown --backends {sorted(unknown)}; choose from fast, mjx, naive_baseline, full_env")
    results, batches, baseline = [], {}, None
    for label, physics, substeps, cfg, with_motion, with_render, cast_only in runs(args):
        if physics not in batches:
            batches[physics] = env_batch(args, physics)
        step = make_step(cfg, substeps, args.mjx_chunk, with_motion, with_render, cast_only)
        seconds = time_step(step, *batches[physics], args.steps, args.repeats)
        rate = args.batch / seconds
        baseline = rate if label == "naive_baseline" else baseline
        result = dict(backend=label, batch=args.batch, height=args.height, width=args.width, boxes=args.boxes,
                      seconds_per_step=seconds, env_steps_per_s=rate,
                      ratio=None if baseline is None else rate / baseline)
        report(result, args.log)
        results.append(result)
    if "full_env" in args.backends.split(","):
        rate = args.batch / full_env_seconds(args)
        fast = next((r["env_steps_per_s"] for r in results if r["backend"] == "fast"), None)
        result = dict(backend="full_env", batch=args.batch, height=args.height, width=args.width, boxes=args.boxes,
                      seconds_per_step=args.batch / rate, env_steps_per_s=rate,
                      ratio=None if baseline is None else rate / baseline,
                      cost_vs_fast=None if fast is None else fast / rate)
        report(result, args.log)
        results.append(result)
    return results


def full_env_seconds(args) -> float:
    """Best seconds per vmapped `NavEnv.step` (random actions, auto-reset) over `args.batch` envs."""
    from memonav_jax.env import episodes, navenv

    pano = render.PanoramaConfig(height=args.height, width=args.width, fast_variant=args.fast_variant)
    env = navenv.NavEnv(navenv.EnvConfig(panorama=pano, motion=motion.MotionConfig(substeps=args.substeps)), args.boxes)
    bank = jax.tree_util.tree_map(jnp.asarray, stack_scenes(make_scenes(args.scenes, args.boxes)))
    kind = "1goal_hard" if args.boxes >= 16 else "1goal_easy"
    params = navenv.build_params(env, bank, episodes.sample_pool(bank, kind, 4 * args.scenes, 0)[1])
    reset = jax.jit(jax.vmap(env.reset, in_axes=(None, 0)))
    step = jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0)))

    def advance(state, key):
        key, sub = jax.random.split(key)
        return step(params, state, jax.random.randint(sub, (args.batch,), 0, 4)), key

    state, key = reset(params, jax.random.split(jax.random.PRNGKey(0), args.batch)), jax.random.PRNGKey(1)
    return best_seconds_per_step(lambda carry: advance(*carry), (state, key), args.steps, args.repeats)


def report(result: dict, log_path: str) -> None:
    """Prints one JSON line (and appends it to `log_path` when given)."""
    line = json.dumps(result)
    print(line, flush=True)
    if log_path:
        with open(log_path, "a") as log:
            log.write(line + "\n")


if __name__ == "__main__":
    main()
