"""`python -m memonav_jax.export --checkpoint RUN_DIR --out EXPORT_DIR`: a portable policy step.

Writes four artefacts:
  policy_step.stablehlo  serialized `jax.export` of
      step(params, obs, state, episode_start, goal_changed) -> (logits, value, new_state)
      with a symbolic batch size `b` (F_loc, memory update, network and forgetting inside; with
      agent.goal_match, F_loc of the goal panoramas too, so the inputs are the same);
  params.npz             every parameter array, keyed by its '/'-joined pytree path;
  initial_state.npz      the one-env recurrent state at an episode start;
  manifest.json          format version, config, the input spec (name, dtype, shape with "b" for
                         the batch) of every input, state keys, sha256 of the other three files.
`memonav_jax.exported.load(EXPORT_DIR)` runs it without building any Flax module; the format is
defined there.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, traverse_util

from memonav_jax import __version__, configlib
from memonav_jax.agent import policy
from memonav_jax.agent.observation import ImageObservation
from memonav_jax.cli import entry_point, refusing
from memonav_jax.exported import ARTEFACTS, BATCH, FORMAT, FORMAT_VERSION, OBS_KEYS, describe_inputs


def obs_specs(batch, height: int, width: int) -> dict:
    """ShapeDtypeStructs of one observation batch (leading dim `batch`, may be symbolic)."""
    return {
        "rgb": jax.ShapeDtypeStruct((batch, height, width, 3), jnp.uint8),
        "depth": jax.ShapeDtypeStruct((batch, height, width, 1), jnp.float32),
        "goal_rgb": jax.ShapeDtypeStruct((batch, height, width, 3), jnp.uint8),
        "goal_depth": jax.ShapeDtypeStruct((batch, height, width, 1), jnp.float32),
    }


def state_template(agent_cfg, batch: int = 1) -> dict:
    """The recurrent state as a plain nested dict (what the exported step takes and returns)."""
    return serialization.to_state_dict(policy.initial_agent_state(agent_cfg, batch))


def make_step_fn(actor):
    """The pure step exported: plain dicts in and out, no Flax objects in the signature.

    params is the `Agent`'s variables {"policy", "loc"}; obs the dict of `OBS_KEYS`, made an
    `ImageObservation` here (with goal_match, `Agent.step` embeds the goal with F_loc itself).
    """
    template = policy.initial_agent_state(actor.cfg, 1)

    def step(params, obs, state, episode_start, goal_changed):
        agent_state = serialization.from_state_dict(template, state)
        out, new_state = actor.agent.step(params, agent_state, ImageObservation.from_dict(obs), episode_start,
                                          goal_changed, jax.random.PRNGKey(0), train=False)
        return out.logits, out.value, serialization.to_state_dict(new_state)

    return step


def export_policy(actor, variables, loc_variables, height: int, width: int, out_dir: str | Path, config: dict) -> Path:
    """Serialises the policy step of `actor` with `variables` into `out_dir`. Returns the directory."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    params = {"policy": variables, "loc": loc_variables}
    (b,) = jax.export.symbolic_shape(BATCH)
    batched = lambda x: jax.ShapeDtypeStruct((b, *x.shape[1:]), x.dtype)
    state_spec = jax.tree_util.tree_map(batched, state_template(actor.cfg))
    flag = jax.ShapeDtypeStruct((b,), jnp.bool_)
    param_spec = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
    obs_spec = obs_specs(b, height, width)
    exported = jax.export.export(jax.jit(make_step_fn(actor)))(param_spec, obs_spec, state_spec, flag, flag)
    blob = exported.serialize()
    (out_dir / "policy_step.stablehlo").write_bytes(blob)
    write_tree(out_dir / "params.npz", params)
    write_tree(out_dir / "initial_state.npz", state_template(actor.cfg))
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "memonav_jax_version": __version__,
        "config": config, "observation": {"height": height, "width": width, "keys": list(OBS_KEYS)},
        "inputs": describe_inputs(obs_spec, state_spec, flag),
        "state_keys": sorted("/".join(k) for k in traverse_util.flatten_dict(state_template(actor.cfg))),
        "num_actions": int(actor.cfg.num_actions),
        "sha256": {name: sha256(out_dir / name) for name in ARTEFACTS},
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return out_dir


def write_tree(path: Path, tree: dict) -> None:
    """Saves a nested dict of arrays as an npz keyed by '/'-joined paths."""
    flat = {"/".join(k): np.asarray(v) for k, v in traverse_util.flatten_dict(tree).items()}
    np.savez(path, **flat)


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@entry_point
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m memonav_jax.export",
                                     description="Export a trained policy's step function as StableHLO + params.")
    parser.add_argument("--checkpoint", required=True, help="run directory (or its checkpoints/ folder)")
    parser.add_argument("--step", type=int, help="checkpoint step (default: latest with a policy)")
    parser.add_argument("--out", required=True, help="export directory to write")
    args = parser.parse_args(argv)
    from memonav_jax.acting.restore import load_policy
    from memonav_jax.checkpoint import CheckpointError

    with refusing(CheckpointError, configlib.ConfigError):
        cfg, actor, variables, loc_variables = load_policy(args.checkpoint, args.step)
    pano = cfg.env.panorama
    out = export_policy(actor, variables, loc_variables, pano.height, pano.width, args.out, configlib.to_dict(cfg))
    print(f"exported to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
