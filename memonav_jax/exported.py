"""Loads and runs an exported policy (see `memonav_jax.export`) without the model code.

    policy = memonav_jax.exported.load("export_dir")
    state = policy.initial_state(batch)
    logits, value, state = policy.step(obs, state, episode_start, goal_changed)

The export format is defined here: `FORMAT`, `FORMAT_VERSION`, the `ARTEFACTS` whose sha256 the
manifest lists, and the input spec (`describe_inputs`) that the manifest carries and `step` checks.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

FORMAT = "memonav_jax.exported_policy"
FORMAT_VERSION = 2  # 2: the manifest carries the input spec ("inputs")
ARTEFACTS = ("policy_step.stablehlo", "params.npz", "initial_state.npz")  # manifest.json lists their sha256
OBS_KEYS = ("rgb", "depth", "goal_rgb", "goal_depth")
BATCH = "b"  # the symbolic batch dimension, as the input spec writes it


class ExportError(RuntimeError):
    """An export directory is missing a file, altered, or of an unknown format."""


class ExportInputError(ValueError):
    """An input of `ExportedPolicy.step` has the wrong name, dtype or shape."""


def describe_inputs(obs, state, flag) -> list[dict]:
    """The input spec: [{"name", "dtype", "shape"}] of the step's inputs, from ShapeDtypeStructs.

    obs: {key: spec}; state: nested {key: spec}; flag: the (b,) bool spec of episode_start and
    goal_changed.  Names are "obs/<key>", "state/<path>", "episode_start", "goal_changed"; a
    symbolic dimension is written as its name ("b").
    """
    flat = {f"obs/{k}": v for k, v in obs.items()}
    flat.update({"state/" + "/".join(k): v for k, v in traverse_util.flatten_dict(state).items()})
    flat.update(episode_start=flag, goal_changed=flag)
    return [{"name": name, "dtype": str(np.dtype(spec.dtype)),
             "shape": [d if isinstance(d, int) else str(d) for d in spec.shape]} for name, spec in flat.items()]


class ExportedPolicy:
    """A deserialized policy step with its parameters; `step` checks its inputs against the
    manifest's spec and compiles once per batch size."""

    def __init__(self, exported, params: dict, state0: dict, manifest: dict):
        self.exported = exported
        self.params = params
        self.state0 = state0
        self.manifest = manifest
        self.inputs = {item["name"]: item for item in manifest["inputs"]}
        self._compiled: dict[int, object] = {}

    @property
    def compiled_batch_sizes(self) -> list[int]:
        """The batch sizes `step` has compiled for so far."""
        return sorted(self._compiled)

    def initial_state(self, batch: int) -> dict:
        """The episode-start recurrent state for `batch` envs (the exported one-env state, tiled)."""
        return jax.tree_util.tree_map(lambda x: jnp.repeat(x, batch, axis=0), self.state0)

    def step(self, obs: Mapping, state: Mapping, episode_start, goal_changed):
        """(obs {"rgb" (B,H,W,3) uint8, "depth" (B,H,W,1) float32, "goal_rgb", "goal_depth"}, state
        (as `initial_state` or a previous step returns it), (B,) bool, (B,) bool) →
        (logits (B,A), value (B,), state).  Raises ExportInputError naming a wrong input."""
        if not isinstance(obs, Mapping) or not isinstance(state, Mapping):
            raise ExportInputError(f"obs and state must be dicts, got {type(obs).__name__} and "
                                   f"{type(state).__name__}")
        missing = [k for k in OBS_KEYS if k not in obs]
        if missing:
            raise ExportInputError(f"obs has no {missing}; it needs {list(OBS_KEYS)}")
        obs = {k: obs[k] for k in OBS_KEYS}
        as_array = lambda flag: flag if hasattr(flag, "dtype") else np.asarray(flag)  # a list of bools
        episode_start, goal_changed = as_array(episode_start), as_array(goal_changed)
        batch = self.check_inputs(obs, state, episode_start, goal_changed)
        if batch not in self._compiled:
            self._compiled[batch] = jax.jit(self.exported.call).lower(
                self.params, obs, state, episode_start, goal_changed).compile()
        return self._compiled[batch](self.params, obs, state, episode_start, goal_changed)

    def check_inputs(self, obs: dict, state: Mapping, episode_start, goal_changed) -> int:
        """The batch size B of the inputs; raises ExportInputError on a missing, extra or
        mismatched input (expected and given dtype and shape named)."""
        given = {f"obs/{k}": v for k, v in obs.items()}
        given.update({"state/" + "/".join(k): v for k, v in traverse_util.flatten_dict(dict(state)).items()})
        given.update(episode_start=episode_start, goal_changed=goal_changed)
        absent = sorted(set(self.inputs) - set(given))
        extra = sorted(set(given) - set(self.inputs))
        if absent or extra:
            raise ExportInputError(f"state keys differ from the export's: missing {absent}, unexpected {extra}; "
                                   "start from `initial_state(batch)` and pass back the state `step` returns")
        batch = None
        for name, spec in self.inputs.items():
            value = given[name]
            dtype, shape = np.dtype(getattr(value, "dtype", np.asarray(value).dtype)), tuple(np.shape(value))
            expected = np.dtype(spec["dtype"])
            if batch is None and len(shape) == len(spec["shape"]) and shape:
                batch = shape[0]
            want = tuple(batch if d == BATCH else d for d in spec["shape"])
            if dtype != expected or shape != want:
                written = "(" + ", ".join(str(d) for d in spec["shape"]) + ")"
                where = "" if batch is None else f" with b = the batch size {batch}"
                raise ExportInputError(f"input {name}: expected {expected} {written}{where}, got {dtype} {shape}")
        return batch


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
                          f"version {manifest.get('format_version')!r} (expected {FORMAT} v{FORMAT_VERSION}; "
                          "re-run `python -m memonav_jax.export` with this version)")
    if not isinstance(manifest.get("inputs"), list):
        raise ExportError(f"{path} has no input spec ('inputs'); re-run `python -m memonav_jax.export`")
    return manifest
