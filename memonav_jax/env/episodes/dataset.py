"""JSON episode datasets: built from scenes, written atomically, read back with validation."""

from __future__ import annotations

import json
import os
import tempfile
from typing import Callable, Mapping

import jax
import numpy as np

from memonav_jax.env.episodes.episode import (
    FORMAT,
    GEODESIC_TOLERANCE,
    KINDS,
    MIXED_KINDS,
    VERSION,
    Episode,
    EpisodeConfig,
    EpisodeError,
    check_kind,
    episode_from_json,
    episode_to_json,
    num_goals_of,
)
from memonav_jax.env.episodes.sampling import sample_episodes
from memonav_jax.env.geodesic import (
    distance_fields_reference,
    grid_graph,
)
from memonav_jax.env.scenes.occupancy import cell_of
from memonav_jax.env.scenes.scene import (
    DEFAULT_NUM_BOXES,
    Scene,
    scene_at,
)


def _scenes_from(bank_or_scene_ids, num_boxes: int) -> list[Scene]:
    """A list of host scenes from a bank, a list of scenes, or a list of scene ids (generated)."""
    if isinstance(bank_or_scene_ids, Scene):
        bank = jax.tree_util.tree_map(np.asarray, bank_or_scene_ids)
        if bank.free.ndim == 2:
            return [bank]
        return [scene_at(bank, i) for i in range(bank.free.shape[0])]
    items = list(bank_or_scene_ids)
    if all(isinstance(s, Scene) for s in items):
        return [jax.tree_util.tree_map(np.asarray, s) for s in items]
    from memonav_jax.env.scenes.procedural import (
        generate_scene,  # only needed when given ids
    )

    return [generate_scene(int(i), num_boxes) for i in items]


def _interleave(per_scene: list[list[Episode]]) -> list[Episode]:
    longest = max((len(e) for e in per_scene), default=0)
    return [eps[i] for i in range(longest) for eps in per_scene if i < len(eps)]


def make_dataset(bank_or_scene_ids, kind: str, count: int, seed: int, split: str = "train",
                 num_boxes: int = DEFAULT_NUM_BOXES, cfg: EpisodeConfig = EpisodeConfig(),
                 progress: bool = False, scene_source: dict | None = None) -> dict:
    """A JSON-ready dataset dict of `count` episodes of `kind`, spread evenly over the scenes.

    bank_or_scene_ids: a `Scene` bank (leading axis S), a list of `Scene`s, or a list of scene
    ids (built with `scenes.generate_scene(id, num_boxes)`).  Each scene draws from its own
    generator seeded by (seed, scene_id, kind), so a scene's episodes do not depend on the others.
    scene_source: the `scenes.source` record that rebuilds the scenes, written as the header's
    "scenes" (for scene ids it defaults to the procedural record; a file without one cannot be
    loaded without a scene lookup).
    """
    check_kind(kind)
    if scene_source is None and not isinstance(bank_or_scene_ids, Scene) and not all(
            isinstance(s, Scene) for s in bank_or_scene_ids):
        from memonav_jax.env.scenes.source import procedural_record

        scene_source = procedural_record(num_boxes)
    scenes = _scenes_from(bank_or_scene_ids, num_boxes)
    if not scenes:
        raise ValueError("make_dataset needs at least one scene")
    counts = [count // len(scenes) + (i < count % len(scenes)) for i in range(len(scenes))]
    iterator = zip(scenes, counts)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, total=len(scenes), desc=f"{split} {kind}", unit="scene")
    per_scene = []
    for scene, n in iterator:
        rng = np.random.default_rng([seed, int(scene.scene_id), KINDS.index(kind)])
        per_scene.append(sample_episodes(scene, kind, n, rng, cfg))
    header = {"format": FORMAT, "version": VERSION, "split": split, "kind": kind, "num_boxes": int(scenes[0].num_boxes),
              "seed": int(seed)}
    if scene_source is not None:
        header["scenes"] = scene_source
    return {**header, "episodes": [episode_to_json(e) for e in _interleave(per_scene)]}


def save_dataset(dataset: dict, path: str) -> None:
    """Writes `dataset` as JSON atomically (temporary file in the same folder, then rename)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_episodes_", suffix=".json")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(dataset, f, indent=None, separators=(",", ":"))
            f.write("\n")
        os.chmod(tmp, 0o644)  # mkstemp creates 0600 files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _read_header(path: str) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
    except OSError as err:
        raise EpisodeError(f"{path}: cannot read the dataset file ({err})") from err
    except json.JSONDecodeError as err:
        raise EpisodeError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise EpisodeError(f"{path}: format is {found!r}, expected {FORMAT!r}")
    if data.get("version") != VERSION:
        raise EpisodeError(f"{path}: version {data.get('version')!r} is not supported (this code reads {VERSION})")
    if data.get("kind") not in KINDS:
        raise EpisodeError(f"{path}: unknown kind {data.get('kind')!r}; expected one of {', '.join(KINDS)}")
    if not isinstance(data.get("episodes"), list):
        raise EpisodeError(f"{path}: 'episodes' must be a list of episode records")
    return data


def _lookup_scene(scenes_lookup, episode: Episode, num_boxes) -> Scene:
    try:
        scene = scenes_lookup.get(episode.scene_id) if isinstance(scenes_lookup, Mapping) else scenes_lookup(episode.scene_id)
    except Exception as err:  # the lookup's own failure says why; keep it in the message
        raise EpisodeError(f"episode {episode.episode_id}: unknown scene id {episode.scene_id} "
                           f"({type(err).__name__}: {err})") from err
    if scene is None:
        raise EpisodeError(f"episode {episode.episode_id}: unknown scene id {episode.scene_id}")
    if num_boxes is not None and scene.num_boxes != num_boxes:
        raise EpisodeError(f"episode {episode.episode_id}: scene {episode.scene_id} has {scene.num_boxes} box slots "
                           f"but the dataset was made with num_boxes={num_boxes}")
    return scene


def check_episode_points(episode: Episode, free: np.ndarray) -> np.ndarray:
    """(k + 1, 2) grid cells of the start and goals of `episode` on the (G, G) bool grid `free`.

    EpisodeError naming the episode if a coordinate or recorded geodesic is not finite, or the
    start or a goal lies inside an obstacle or off the navigable area.  `load_dataset` and
    `pool.build_pool` both check every episode with it.
    """
    if not (np.all(np.isfinite(episode.start)) and np.all(np.isfinite(episode.goals))):
        raise EpisodeError(f"episode {episode.episode_id}: the start and goal coordinates must be finite numbers, "
                           f"got start {np.asarray(episode.start).tolist()} and goals {np.asarray(episode.goals).tolist()}")
    if not np.all(np.isfinite(episode.geodesic)) or np.any(np.asarray(episode.geodesic) < 0):
        raise EpisodeError(f"episode {episode.episode_id}: recorded leg geodesics must be finite and >= 0, "
                           f"got {np.asarray(episode.geodesic).tolist()}")
    cells = cell_of(episode.points())
    names = ["start"] + [f"goal {k}" for k in range(episode.num_goals)]
    for name, cell, xy in zip(names, cells, episode.points()):
        on_grid = np.all((cell >= 0) & (cell < np.array(free.shape)))
        if not on_grid or not free[cell[0], cell[1]]:
            raise EpisodeError(f"episode {episode.episode_id}: {name} at ({xy[0]:.2f}, {xy[1]:.2f}) is inside an "
                               f"obstacle or outside the navigable area of scene {episode.scene_id}")
    return cells


def check_leg_length(episode: Episode, leg: int, distance: float) -> None:
    """EpisodeError unless leg `leg`'s recomputed geodesic `distance` (metres) is finite and within
    GEODESIC_TOLERANCE of the recorded one (shared by `load_dataset` and `pool.build_pool`)."""
    where = "the start" if leg == 0 else f"goal {leg - 1}"
    if not np.isfinite(distance):
        raise EpisodeError(f"episode {episode.episode_id}: goal {leg} is unreachable from {where} (infinite geodesic)")
    if abs(distance - float(episode.geodesic[leg])) > GEODESIC_TOLERANCE:
        raise EpisodeError(f"episode {episode.episode_id}: recorded geodesic {float(episode.geodesic[leg]):.2f} m of "
                           f"leg {leg} disagrees with the recomputed {distance:.2f} m (tolerance {GEODESIC_TOLERANCE} m)")


def _check_geodesics(episodes: list[Episode], scene: Scene, tolerance: float) -> None:
    """Recomputes every leg of `episodes` (all in `scene`) and compares with the recorded ones."""
    free = np.asarray(scene.free, bool)
    cells = [check_episode_points(e, free) for e in episodes]
    graph = grid_graph(free)
    goal_cells = np.concatenate([c[1:] for c in cells])
    limit = float(max(np.max(e.geodesic) for e in episodes)) + tolerance + 1.0
    fields = distance_fields_reference(free, goal_cells, graph=graph, limit=limit)
    offset = 0
    for e, c in zip(episodes, cells):
        for k in range(e.num_goals):
            d = float(fields[offset + k][c[k][0], c[k][1]])
            if not np.isfinite(d):  # beyond the limit: the leg's own unlimited field says how far
                d = float(distance_fields_reference(free, c[k + 1][None], graph=graph)[0][c[k][0], c[k][1]])
            check_leg_length(e, k, d)
        offset += e.num_goals


def allowed_goal_counts(kind: str) -> tuple[int, ...]:
    """Sorted goal counts an episode of a `kind` dataset may have: the kind's own count, or for a mixed
    kind (MIXED_KINDS) the counts of its component kinds (e.g. "imitation": (1, 2, 3, 4))."""
    components = MIXED_KINDS.get(kind, (kind,))
    return tuple(sorted({num_goals_of(k) for k in components}))


def scene_source_of(path: str, data: dict | None = None) -> dict:
    """The "scenes" record of a dataset file (`scenes.source`); EpisodeError if it has none."""
    data = _read_header(path) if data is None else data
    record = data.get("scenes")
    if not isinstance(record, dict):
        raise EpisodeError(f"{path}: the file does not say which scenes it was made on (no 'scenes' header); "
                           "regenerate it with tools/make_episodes.py")
    return record


def dataset_num_boxes(path: str) -> int:
    """The box-slot count of a dataset file's scenes (its "scenes" record)."""
    record = scene_source_of(path)
    if not isinstance(record.get("num_boxes"), int):
        raise EpisodeError(f"{path}: the 'scenes' header has no integer num_boxes")
    return record["num_boxes"]


def dataset_scene_lookup(path: str, data: dict | None = None) -> Callable[[int], Scene | None]:
    """scene id → `Scene` rebuilt from the file's "scenes" record; EpisodeError if it cannot be."""
    from memonav_jax.env.scenes.source import SceneSourceError, scene_lookup

    try:
        return scene_lookup(scene_source_of(path, data), where=path, base_dir=os.path.dirname(os.path.abspath(path)))
    except SceneSourceError as err:
        raise EpisodeError(str(err)) from err


def load_dataset(path: str, scenes_lookup: Callable[[int], Scene | None] | Mapping[int, Scene] | None = None,
                 check_geodesic: bool = True) -> list[Episode]:
    """Reads and validates a dataset file; returns its episodes in file order.

    scenes_lookup: scene id → `Scene` (a callable that returns None or raises for unknown ids,
    or a mapping); None rebuilds the scenes from the file's "scenes" record.  Raises EpisodeError for bad JSON, a wrong format, version or kind, a
    malformed record (or a goal count other than the kind's; for a mixed kind, other than its component kinds'), an unknown scene, a start or goal outside the free cells, an unreachable goal, or a
    recorded leg geodesic more than 0.3 m from the recomputed one (skipped if not check_geodesic).
    """
    data = _read_header(path)
    if scenes_lookup is None:
        scenes_lookup = dataset_scene_lookup(path, data)
    episodes = [episode_from_json(r) for r in data["episodes"]]
    allowed_goals = allowed_goal_counts(data["kind"])
    for e in episodes:
        if e.num_goals not in allowed_goals:
            kind = data["kind"]
            if kind in MIXED_KINDS:
                has = (f"{', '.join(map(str, allowed_goals[:-1]))} or {allowed_goals[-1]} "
                       f"(a mix of {', '.join(MIXED_KINDS[kind])})")
            else:
                has = str(allowed_goals[0])
            raise EpisodeError(f"episode {e.episode_id}: {e.num_goals} goals, but kind {kind} has {has}")
    ids = [e.episode_id for e in episodes]
    if len(set(ids)) != len(ids):
        duplicate = next(i for i in ids if ids.count(i) > 1)
        raise EpisodeError(f"{path}: episode id {duplicate} appears more than once")
    by_scene: dict[int, list[Episode]] = {}
    for e in episodes:
        by_scene.setdefault(e.scene_id, []).append(e)
    for group in by_scene.values():
        scene = jax.tree_util.tree_map(np.asarray, _lookup_scene(scenes_lookup, group[0], data.get("num_boxes")))
        if check_geodesic:
            _check_geodesics(group, scene, GEODESIC_TOLERANCE)
        else:
            for e in group:
                check_episode_points(e, np.asarray(scene.free, bool))
    return episodes


