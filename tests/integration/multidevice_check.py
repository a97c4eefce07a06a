"""Run in a subprocess with 4 host devices: BC, PPO and evaluation on 4 devices equal 1 device.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m tests.integration.multidevice_check
Prints one JSON line {"bc": max |Δparam|, "ppo": ..., "evaluate_pool": max |Δmeasure|}.
"""

import json
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from memonav_jax import (
    parallel,  # noqa: E402
    world,  # noqa: E402
)
from memonav_jax.acting.actor import Actor  # noqa: E402
from memonav_jax.evaluate.batch import evaluate_pool  # noqa: E402
from memonav_jax.train import bc, ppo  # noqa: E402
from memonav_jax.train import job as job_lib
from memonav_jax.train.state import new_train_state  # noqa: E402
from tests.helpers import tiny_config  # noqa: E402


def max_abs_diff(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def main():
    assert jax.device_count() == 4, jax.devices()
    cfg = tiny_config("bc.num_envs=8", "ppo.num_envs=8", "ppo.minibatches=2")
    env = world.make_env(cfg)
    key = jax.random.PRNGKey(0)
    params = world.episode_params(env, world.scene_bank(cfg, "train"), cfg.pool.kind, 8, 0)
    single = Actor(env, cfg.agent)
    variables = job_lib.fresh_policy(cfg, key)
    loc = job_lib.fresh_loc(single, cfg, key)
    results = {}
    for stage, make_opt, update in (("bc", bc.bc_optimizer(cfg.bc), None), ("ppo", ppo.ppo_optimizer(cfg.ppo), None)):
        outs = []
        for devices in (1, 4):
            mesh = parallel.make_mesh(devices)
            actor = Actor(env, cfg.agent, mesh=mesh if devices > 1 else None)
            state = parallel.replicate(new_train_state(variables, loc, make_opt, key), mesh)
            p = parallel.replicate(params, mesh)
            if stage == "bc":
                streams = jax.jit(lambda pp: bc.initial_streams(actor, cfg.bc, pp, key))(p)
                new_state, _, _ = jax.jit(lambda pp, s, st: bc.bc_update(actor, cfg.bc, pp, s, st))(p, state, streams)
            else:
                carry = parallel.shard_envs(jax.jit(actor.initial_carry, static_argnums=2)(p, key, 8), mesh)
                new_state, _, _ = jax.jit(lambda pp, s, c: ppo.ppo_update(actor, cfg.ppo, pp, s, c))(p, state, carry)
            outs.append(jax.device_get(new_state.params))
        results[stage] = max_abs_diff(*outs)
    mesh = parallel.make_mesh(4)
    pooled = [evaluate_pool(Actor(env, cfg.agent, mesh=m), variables, loc, params, key, chunk=8, mesh=m)
              for m in (None, mesh)]
    results["evaluate_pool"] = max_abs_diff(pooled[0], pooled[1])
    print(json.dumps(results))


if __name__ == "__main__":
    main()
