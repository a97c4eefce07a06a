"""Loads and runs an exported policy (see `memonav_jax.export`) without the model code.

    policy = memonav_jax.exported.load("export_dir")
    state = policy.initial_state(batch)
    logits, value, state = policy.step(obs, state, episode_start, goal_changed)
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

FORMAT = "memonav_jax.exported_policy"
FORMAT_VERSION = 1
ARTEFACTS = ("policy_step.stablehlo", "params.npz", "initial_state.npz")


class ExportError(RuntimeError):
    """An export directory is missing a file, altered, or of an unknown format."""


class ExportedPolicy:
    """A deserialized policy step with its parameters; `step` is jit-compiled on first use."""

    def __init__(self, exported, params: dict, state0: dict, manifest: dict):
        self.exported = exported
        self.params = params
        self.state0 = state0
        self.manifest = manifest
        self._call = jax.jit(exported.call)

    def initial_state(self, batch: int) -> dict:
        """The episode-start recurrent state for `batch` envs (the exported one-env state, tiled)."""
        return jax.tree_util.tree_map(lambda x: jnp.repeat(x, batch, axis=0), self.state0)

    def step(self, obs: dict, state: dict, episode_start, goal_changed):
        """(obs dict of (B,H,W,·) arrays, state, (B,) bool, (B,) bool) → (logits (B,A), value (B,), state)."""
        obs = {k: obs[k] for k in ("rgb", "depth", "goal_rgb", "goal_depth")}
        return self._call(self.params, obs, state, jnp.asarray(episode_start, bool), jnp.asarray(goal_changed, bool))


def load(export_dir: str | Path, verify: bool = True) -> ExportedPolicy:
    """Loads an export directory; checks the manifest's format and (if `verify`) the files' sha256."""
    export_dir = Path(export_dir)
    manifest = read_manifest(export_dir)
    for name in ARTEFACTS:
        path = export_dir / name
        if not path.is_file():
            raise ExportError(f"{path} is missing; re-run `python -m memonav_jax.export`")
        if verify and hashlib.sha256(path.read_bytes()).hexdigest() != manifest["sha256"].get(name):
            raise ExportError(f"{path} does not match the sha256 in manifest.json: the file was altered or is "
                              "from another export")
    try:
        exported = jax.export.deserialize(bytearray((export_dir / "policy_step.stablehlo").read_bytes()))
        params, state0 = read_tree(export_dir / "params.npz"), read_tree(export_dir / "initial_state.npz")
    except Exception as exc:
        raise ExportError(f"cannot read the export in {export_dir}: {type(exc).__name__}: {exc}") from exc
    return ExportedPolicy(exported, params, state0, manifest)


def read_tree(path: Path) -> dict:
    """A nested dict of arrays from an npz whose keys are '/'-joined paths."""
    with np.load(path) as flat:
        return traverse_util.unflatten_dict({tuple(k.split("/")): jnp.asarray(flat[k]) for k in flat.files})


def read_manifest(export_dir: Path) -> dict:
    path = export_dir / "manifest.json"
    if not path.is_file():
        raise ExportError(f"{path} is missing: {export_dir} is not an export directory")
    try:
        manifest = json.loads(path.read_text())
    except ValueError as exc:
        raise ExportError(f"{path} is not valid JSON ({exc})") from exc
    if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        raise ExportError(f"{path}: unknown export format {manifest.get('format')!r} "
                          f"version {manifest.get('format_version')!r} (expected {FORMAT} v{FORMAT_VERSION})")
    return manifest
