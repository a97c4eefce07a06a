"""Run in a subprocess with 4 host devices: BC, PPO and evaluation on 4 devices equal 1 device.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m tests.integration.multidevice_check
Prints one JSON line {"bc": max |Δparam|, "ppo": ..., "evaluate_pool": max |Δmeasure|}.

Its time is XLA compiling each update and the evaluation twice (1 device, then the 4-device mesh),
so it compiles at the LLVM level the CLIs and the other tests use on a CPU-only host, makes the
inputs that are not compared (networks, BC's expert streams) once, and keeps the networks narrow.
"""

import json
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from memonav_jax.compilation import lighter_cpu_codegen  # noqa: E402

lighter_cpu_codegen()  # before JAX starts its backend, as the CLIs and tests/conftest.py do

import jax  # noqa: E402
import numpy as np  # noqa: E402

from memonav_jax import (
    parallel,  # noqa: E402
    world,  # noqa: E402
)
from memonav_jax.acting.actor import Actor  # noqa: E402
from memonav_jax.evaluate.batch import evaluate_pool  # noqa: E402
from memonav_jax.train import bc, ppo  # noqa: E402
from memonav_jax.train import job as job_lib  # noqa: E402
from memonav_jax.train.state import new_train_state  # noqa: E402
from tests.helpers import tiny_config  # noqa: E402

DEVICES = 4
ENVS = 8  # two per device, so that each device's shard is a batch
OVERRIDES = (
    f"bc.num_envs={ENVS}", f"ppo.num_envs={ENVS}", "ppo.minibatches=2", "bc.clip_len=3", "ppo.rollout_len=3",
    "ppo.value_warmup_updates=0",  # the whole policy learns in the compared update, not the critic alone
    "agent.embed_dim=8", "agent.hidden=8", "agent.ffn=8", "agent.vis_base_width=2", "agent.loc_base_width=2",
)


def max_abs_diff(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def main():
    assert jax.device_count() == DEVICES, jax.devices()
    cfg = tiny_config(*OVERRIDES)
    env = world.make_env(cfg)
    key = jax.random.PRNGKey(0)
    params = world.episode_params(env, world.scene_bank(cfg, "train"), cfg.pool.kind, ENVS, 0)
    single = Actor(env, cfg.agent)
    variables = job_lib.fresh_policy(cfg, key)
    loc = job_lib.fresh_loc(single, cfg, key)
    # BC's input, made once (its env steps are the BC update's own): both updates start from the same streams
    streams = jax.device_get(jax.jit(lambda pp: bc.initial_streams(single, cfg.bc, pp, key))(params))

    def run(devices: int) -> dict:
        """The BC and PPO updates and the pool's evaluation on `devices` devices (1: no mesh in the actor)."""
        mesh = parallel.make_mesh(devices)
        actor_mesh = mesh if devices > 1 else None
        actor = Actor(env, cfg.agent, mesh=actor_mesh)
        p = parallel.replicate(params, mesh)
        out = {}
        state = parallel.replicate(new_train_state(variables, loc, bc.bc_optimizer(cfg.bc), key), mesh)
        new_state, _, _ = jax.jit(lambda pp, s, st: bc.bc_update(actor, cfg.bc, pp, s, st))(
            p, state, parallel.shard_envs(streams, mesh))
        out["bc"] = jax.device_get(new_state.params)
        state = parallel.replicate(new_train_state(variables, loc, ppo.ppo_optimizer(cfg.ppo), key), mesh)
        carry = parallel.shard_envs(jax.jit(actor.initial_carry, static_argnums=2)(p, key, ENVS), mesh)
        new_state, _, _ = jax.jit(lambda pp, s, c: ppo.ppo_update(actor, cfg.ppo, pp, s, c))(p, state, carry)
        out["ppo"] = jax.device_get(new_state.params)
        out["evaluate_pool"] = evaluate_pool(actor, variables, loc, params, key, chunk=ENVS, mesh=actor_mesh)
        return out

    one, four = run(1), run(DEVICES)
    print(json.dumps({name: max_abs_diff(one[name], four[name]) for name in one}))


if __name__ == "__main__":
    main()
