"""Data parallelism with JAX's own machinery: one mesh axis `data` over the devices.

Envs (and everything with a leading env axis: env state, agent state) are sharded along `data`;
parameters, optimiser state and env params (scenes, episode pools) are replicated; `jax.jit`
partitions the update and averages gradients itself (the loss is a mean over the sharded batch).
No pmap.  Several hosts: call `initialize_distributed()` first on every host (it wraps
`jax.distributed.initialize()`), then build the mesh over all global devices.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "data"


def initialize_distributed() -> bool:
    """Joins a multi-host run when the standard JAX coordinator variables are set.

    Reads JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID (or lets
    `jax.distributed.initialize()` detect a cluster such as SLURM when MEMONAV_DISTRIBUTED=1).
    Returns True when a distributed run was initialised.
    """
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
            process_id=int(os.environ["JAX_PROCESS_ID"]),
        )
        return True
    if os.environ.get("MEMONAV_DISTRIBUTED") == "1":
        jax.distributed.initialize()
        return True
    return False


def make_mesh(devices: int = 0) -> Mesh:
    """A 1-D mesh with axis `data` over the first `devices` devices (0 = all)."""
    available = jax.devices()
    if devices < 0:
        raise ValueError(f"devices must be >= 0 (0 = all {len(available)}), got {devices}")
    count = len(available) if devices == 0 else devices
    if count > len(available):
        raise ValueError(f"asked for {count} devices but only {len(available)} are visible "
                         f"({available[0].platform}); lower run.devices / --devices")
    return Mesh(np.asarray(available[:count]), (AXIS,))


def check_divisible(num_envs: int, mesh: Mesh, what: str = "num_envs") -> None:
    """Raises a clear error when the global env count does not split evenly over the mesh."""
    n = mesh.size
    if num_envs % n:
        raise ValueError(f"{what}={num_envs} does not divide evenly over {n} devices; use a multiple of {n} "
                         f"(e.g. {max(n, num_envs // n * n)})")


def env_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def shard_envs(tree, mesh: Mesh):
    """Places every leaf (leading env axis) sharded along `data`; scalars are replicated."""
    def put(x):
        x = jax.numpy.asarray(x)
        return jax.device_put(x, env_sharding(mesh) if x.ndim else replicated(mesh))
    return jax.tree_util.tree_map(put, tree)


def replicate(tree, mesh: Mesh):
    """Places every leaf replicated over the mesh."""
    return jax.tree_util.tree_map(lambda x: jax.device_put(jax.numpy.asarray(x), replicated(mesh)), tree)


def constrain_envs(tree, mesh: Mesh | None):
    """Inside jit: pins leaves with a leading env axis to the `data` sharding (no-op without a mesh)."""
    if mesh is None:
        return tree

    def pin(x):
        spec = PartitionSpec(AXIS) if x.ndim else PartitionSpec()
        return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))

    return jax.tree_util.tree_map(pin, tree)
