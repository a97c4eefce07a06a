"""Where a set of scenes comes from, as a JSON record that rebuilds them.

An episode file carries one of these records (its ``"scenes"`` header), so evaluation and the
picture tools rebuild the file's scenes from the file, never from a training config:

* ``{"source": "procedural", "num_boxes": N, "generator_version": V}``: house ``scene_id`` of
  `procedural.generate_scene`; a file made by another generator version is refused.
* ``{"source": "room", "num_boxes": N, "room_size": S}``: the walled S × S m room, scene id 0.
* ``{"source": "mjcf", "num_boxes": N, "start": [x, y] | null, "files": [{"scene_id": k,
  "path": P, "sha256": H}, ...]}``: the user's MJCF files (`mjcf.load_mjcf_scene`).  A relative
  path is read from the working directory, else next to the episode file; a file whose bytes no
  longer match its hash is refused.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

from memonav_jax.env.scenes import mjcf, procedural
from memonav_jax.env.scenes.scene import Scene
from memonav_jax.env.scenes.simple import box_room

SourceKind = Literal["procedural", "room", "mjcf"]
SOURCES = ("procedural", "room", "mjcf")


class SceneSourceError(ValueError):
    """A scene record that cannot rebuild its scenes; the message says why and what to do."""


def procedural_record(num_boxes: int) -> dict:
    """The record of procedural houses with `num_boxes` slots, this generator version."""
    return {"source": "procedural", "num_boxes": int(num_boxes), "generator_version": procedural.GENERATOR_VERSION}


def room_record(room_size: float, num_boxes: int) -> dict:
    """The record of the walled `room_size` m room (scene id 0)."""
    return {"source": "room", "num_boxes": int(num_boxes), "room_size": float(room_size)}


def mjcf_scenes(paths: Sequence[str], num_boxes: int, start: Sequence[float] | None = None) -> tuple[list[Scene], dict]:
    """The user's MJCF scenes (scene ids 0.. in file order, see `mjcf.scene_files`) and their record."""
    files = mjcf.scene_files(paths)
    loaded = [mjcf.load_mjcf_scene(f, num_boxes, scene_id=k, start=start) for k, f in enumerate(files)]
    record = {"source": "mjcf", "num_boxes": int(num_boxes), "start": None if start is None else [float(v) for v in start],
              "files": [{"scene_id": k, "path": str(f), "sha256": m.sha256} for k, (f, m) in enumerate(zip(files, loaded))]}
    return [m.scene for m in loaded], record


def config_record(scenes_cfg) -> dict:
    """The record of a `config.ScenesConfig` (for mjcf it hashes the files, so they must exist)."""
    if scenes_cfg.source == "procedural":
        return procedural_record(scenes_cfg.num_boxes)
    if scenes_cfg.source == "room":
        return room_record(scenes_cfg.room_size, scenes_cfg.num_boxes)
    return mjcf_scenes(scenes_cfg.paths, scenes_cfg.num_boxes, scenes_cfg.start)[1]


def scene_lookup(record: dict, where: str = "", base_dir: str | Path | None = None) -> Callable[[int], Scene | None]:
    """scene id → `Scene` (None for an id the record does not hold) rebuilding `record`'s scenes.

    where: what holds the record (named in errors).  base_dir: folder for relative mjcf paths
    that do not exist from the working directory.  Raises `SceneSourceError` for a malformed
    record, a procedural record of another generator version, or a changed or missing mjcf file.
    """
    prefix = f"{where}: " if where else ""
    if not isinstance(record, dict) or record.get("source") not in SOURCES:
        found = record.get("source") if isinstance(record, dict) else record
        raise SceneSourceError(f"{prefix}scene source {found!r} is not one of {', '.join(SOURCES)}")
    num_boxes = record.get("num_boxes")
    if not isinstance(num_boxes, int) or num_boxes < 3:
        raise SceneSourceError(f"{prefix}scenes.num_boxes must be an int >= 3, got {num_boxes!r}")
    if record["source"] == "procedural":
        return _procedural_lookup(record, num_boxes, prefix)
    if record["source"] == "room":
        size = float(record.get("room_size", 0.0))
        room = box_room((size, size), num_boxes=num_boxes, scene_id=0)
        return lambda scene_id: room if scene_id == 0 else None
    return _mjcf_lookup(record, num_boxes, prefix, base_dir)


def _procedural_lookup(record: dict, num_boxes: int, prefix: str):
    version = record.get("generator_version")
    if version != procedural.GENERATOR_VERSION:
        raise SceneSourceError(f"{prefix}made with house generator version {version}, but this code generates "
                               f"version {procedural.GENERATOR_VERSION}: its houses differ; regenerate the episodes "
                               f"with tools/make_episodes.py")
    cache: dict[int, Scene] = {}

    def lookup(scene_id: int):
        if scene_id < 0:
            return None
        if scene_id not in cache:
            cache[scene_id] = procedural.generate_scene(scene_id, num_boxes)
        return cache[scene_id]

    return lookup


def _resolve(path: str, base_dir, prefix: str) -> Path:
    candidate = Path(path).expanduser()
    if candidate.is_file() or candidate.is_absolute() or base_dir is None:
        return candidate
    beside = Path(base_dir) / candidate
    return beside if beside.is_file() else candidate


def _mjcf_lookup(record: dict, num_boxes: int, prefix: str, base_dir):
    files = record.get("files")
    if not isinstance(files, list) or not files:
        raise SceneSourceError(f"{prefix}an mjcf scene source needs a non-empty 'files' list")
    by_id = {int(f["scene_id"]): f for f in files}
    cache: dict[int, Scene] = {}

    def lookup(scene_id: int):
        if scene_id not in by_id:
            return None
        if scene_id not in cache:
            entry = by_id[scene_id]
            path = _resolve(entry["path"], base_dir, prefix)
            if not path.is_file():
                raise SceneSourceError(f"{prefix}MJCF scene file {entry['path']} (scene {scene_id}) not found")
            if mjcf.file_sha256(path) != entry.get("sha256"):
                raise SceneSourceError(f"{prefix}MJCF scene file {path} (scene {scene_id}) changed since the episodes "
                                       "were made (its sha256 differs); regenerate them with tools/make_episodes.py "
                                       "--scenes")
            cache[scene_id] = mjcf.load_mjcf_scene(path, num_boxes, scene_id=scene_id, start=record.get("start")).scene
        return cache[scene_id]

    return lookup
