"""Navigation episodes: sampling by the paper's rules, JSON datasets, and device episode pools.

An episode is a start pose and 1–4 goal poses in one scene.  Positions are occupancy-cell
centres; yaw is radians (left turns increase it).  A goal's yaw is the random heading at which
its goal image is rendered.

Kinds (REFERENCE.md §11, DESIGN.md "Episodes"):
  * ``1goal_easy`` / ``1goal_medium`` / ``1goal_hard``: one goal whose geodesic distance from the
    start is 1.5–3 / 3–5 / 5–10 m; ``1goal_random``: 1.5–10 m (the IL collection range).
    The start yaw is random.
  * ``2goal`` / ``3goal`` / ``4goal``, the five rules of the multi-goal generator:
      1. no obstacle near a goal: every goal is at least `goal_clearance` (0.4 m) from any
         obstacle surface (and the house border);
      2. successive goals are close: every leg is 1–10 m geodesic;
      3. one floor (always true: scenes are single-storey);
      4. mutually reachable: all points lie in the scene's single free region (checked: every
         leg is finite);
      5. the final goal lies within 1.5 m (geodesic) of the start or of an earlier goal other
         than the one just before it.
    Each intermediate goal is the candidate, among `num_candidates` random ones that satisfy the
    rules, with the largest mean geodesic distance to all previous points.  The start yaw faces
    the first goal (straight-line direction).

JSON dataset (written by `save_dataset`, read by `load_dataset`; also docs/episodes.md)::

    {"format": "memonav_jax.episodes", "version": 1,
     "split": "test", "kind": "2goal", "num_boxes": 64, "seed": 0,
     "episodes": [{"episode_id": "s00012_2goal_0003", "scene_id": 12,
                   "start": [x, y, yaw], "goals": [[x, y, yaw], ...],
                   "geodesic": [leg_1, ...]}, ...]}

``geodesic[k]`` is the geodesic distance in metres of leg k (start → goal 0, goal k−1 → goal k).
Unknown top-level keys are ignored.  Episodes are ordered round-robin over scenes, so any prefix
of the list covers the scenes evenly.

`EpisodePool` holds P episodes as device arrays with their distance fields, for `navenv` to
gather from at reset (fields are built here, never inside the env step).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from memonav_jax.env.geodesic import distance_fields, distance_fields_reference, grid_graph
from memonav_jax.env.occupancy import blocked_cells, cell_of
from memonav_jax.env.scene import DEFAULT_NUM_BOXES, Scene, cell_centers, scene_at

FORMAT = "memonav_jax.episodes"
VERSION = 1
ONE_GOAL_RANGES = {
    "1goal_easy": (1.5, 3.0),
    "1goal_medium": (3.0, 5.0),
    "1goal_hard": (5.0, 10.0),
    "1goal_random": (1.5, 10.0),
}
MULTI_GOAL_COUNTS = {"2goal": 2, "3goal": 3, "4goal": 4}
KINDS = tuple(ONE_GOAL_RANGES) + tuple(MULTI_GOAL_COUNTS)
GEODESIC_TOLERANCE = 0.3  # metres a recorded leg may differ from the recomputed one


class EpisodeError(ValueError):
    """A dataset file or an episode in it is invalid; the message names the episode and the fault."""


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Sampling rules (defaults: REFERENCE.md §11 multi-goal generator).

    goal_clearance: metres from a goal to the nearest obstacle surface.
    leg_range: (min, max) geodesic metres of every multi-goal leg.
    final_goal_radius: the last multi-goal goal lies within this geodesic distance of the start
      or of an earlier goal (not the one just before it).
    num_candidates: random candidates scored when choosing an intermediate goal.
    max_tries: attempts per episode before the scene is declared unable to hold the kind.
    """

    goal_clearance: float = 0.4
    leg_range: tuple[float, float] = (1.0, 10.0)
    final_goal_radius: float = 1.5
    num_candidates: int = 16
    max_tries: int = 200

    def __post_init__(self):
        lo, hi = self.leg_range
        if not 0 <= lo < hi:
            raise ValueError(f"episodes.leg_range must be (min, max) with 0 <= min < max, got {self.leg_range}")
        if self.goal_clearance < 0 or self.final_goal_radius <= 0:
            raise ValueError("episodes.goal_clearance must be >= 0 and final_goal_radius > 0")
        if self.num_candidates < 1 or self.max_tries < 1:
            raise ValueError("episodes.num_candidates and episodes.max_tries must be at least 1")


def num_goals_of(kind: str) -> int:
    """Goals per episode of `kind` (one of KINDS)."""
    check_kind(kind)
    return MULTI_GOAL_COUNTS.get(kind, 1)


def check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown episode kind {kind!r}; choose one of {', '.join(KINDS)}")


# -- the host record ----------------------------------------------------------------------------
@struct.dataclass
class Episode:
    """One episode on the host.

    episode_id: str.  scene_id: int.  start: (3,) float32 [x, y, yaw].  goals: (k, 3) float32
    [x, y, yaw] per goal.  geodesic: (k,) float32 leg distances in metres (leg 0 from the start).
    """

    episode_id: str = struct.field(pytree_node=False)
    scene_id: int = struct.field(pytree_node=False)
    start: np.ndarray
    goals: np.ndarray
    geodesic: np.ndarray

    @property
    def num_goals(self) -> int:
        return int(self.goals.shape[0])

    def points(self) -> np.ndarray:
        """(k + 1, 2) positions: the start, then each goal."""
        return np.concatenate([self.start[None, :2], self.goals[:, :2]])


def episode_to_json(episode: Episode) -> dict:
    """The JSON record of one episode (floats rounded to 0.1 mm)."""
    def rounded(a):
        return np.round(np.asarray(a, np.float64), 4).tolist()

    return {"episode_id": episode.episode_id, "scene_id": int(episode.scene_id), "start": rounded(episode.start),
            "goals": rounded(episode.goals), "geodesic": rounded(episode.geodesic)}


def episode_from_json(record) -> Episode:
    """Parses one JSON episode record; raises EpisodeError on missing fields or bad shapes."""
    label = record.get("episode_id", "<no episode_id>") if isinstance(record, dict) else "<not an object>"
    try:
        start = np.asarray(record["start"], np.float32)
        goals = np.asarray(record["goals"], np.float32)
        legs = np.asarray(record["geodesic"], np.float32)
        episode = Episode(episode_id=str(record["episode_id"]), scene_id=int(record["scene_id"]),
                          start=start, goals=goals, geodesic=legs)
    except (KeyError, TypeError, ValueError) as err:
        raise EpisodeError(f"episode {label}: malformed record ({type(err).__name__}: {err}); it needs "
                           "episode_id, scene_id, start [x,y,yaw], goals [[x,y,yaw],...], geodesic [...]") from err
    if start.shape != (3,) or goals.ndim != 2 or goals.shape[1:] != (3,) or len(goals) == 0:
        raise EpisodeError(f"episode {label}: start must be [x, y, yaw] and goals a non-empty list of "
                           f"[x, y, yaw]; got shapes {start.shape} and {goals.shape}")
    if legs.shape != (len(goals),):
        raise EpisodeError(f"episode {label}: geodesic needs one entry per goal ({len(goals)}), got {legs.shape}")
    if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goals)) and np.all(np.isfinite(legs))):
        raise EpisodeError(f"episode {label}: start, goals and geodesic must be finite numbers")
    return episode


# -- sampling -----------------------------------------------------------------------------------
class _SceneGeodesics:
    """Host-side geodesic helper for one scene: candidate cells and cached single-source fields."""

    def __init__(self, scene: Scene, cfg: EpisodeConfig):
        self.free = np.asarray(scene.free, bool)
        self.graph = grid_graph(self.free)
        near_obstacle = blocked_cells(np.asarray(scene.box_center), np.asarray(scene.box_half),
                                      np.asarray(scene.box_yaw), np.asarray(scene.box_valid),
                                      np.asarray(scene.extent), radius=cfg.goal_clearance,
                                      grid_size=self.free.shape[0])
        self.start_cells = np.argwhere(self.free)
        self.goal_ok = self.free & ~near_obstacle
        self.centers = cell_centers(self.free.shape[0])
        self._cache: dict[tuple[int, int], np.ndarray] = {}

    def field(self, cell) -> np.ndarray:
        """(G, G) metres from `cell` (2,) to every cell."""
        key = (int(cell[0]), int(cell[1]))
        if key not in self._cache:
            self._cache[key] = distance_fields_reference(self.free, np.array([key]), graph=self.graph)[0]
        return self._cache[key]

    def forget(self) -> None:
        """Drops the cached fields (called per episode, so memory stays bounded)."""
        self._cache.clear()

    def position(self, cell) -> np.ndarray:
        return np.array([self.centers[cell[0]], self.centers[cell[1]]], np.float32)


def _random_cell(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    cells = np.argwhere(mask)
    return cells[rng.integers(len(cells))]


def _one_goal_cells(geo: _SceneGeodesics, kind: str, rng) -> list[np.ndarray] | None:
    lo, hi = ONE_GOAL_RANGES[kind]
    start = geo.start_cells[rng.integers(len(geo.start_cells))]
    d = geo.field(start)
    ok = geo.goal_ok & (d >= lo) & (d <= hi)
    return [start, _random_cell(ok, rng)] if ok.any() else None


def _next_intermediate(geo: _SceneGeodesics, cells: list, cfg: EpisodeConfig, rng) -> np.ndarray | None:
    lo, hi = cfg.leg_range
    d_prev = geo.field(cells[-1])
    candidates = np.argwhere(geo.goal_ok & (d_prev >= lo) & (d_prev <= hi))
    if len(candidates) == 0:
        return None
    picks = candidates[rng.choice(len(candidates), min(cfg.num_candidates, len(candidates)), replace=False)]
    mean_distance = np.mean([geo.field(c)[picks[:, 0], picks[:, 1]] for c in cells], axis=0)
    return picks[int(np.argmax(mean_distance))]


def _final_goal(geo: _SceneGeodesics, cells: list, cfg: EpisodeConfig, rng) -> np.ndarray | None:
    lo, hi = cfg.leg_range
    d_prev = geo.field(cells[-1])
    near_earlier = np.min([geo.field(c) for c in cells[:-1]], axis=0) <= cfg.final_goal_radius
    ok = geo.goal_ok & (d_prev >= lo) & (d_prev <= hi) & near_earlier
    return _random_cell(ok, rng) if ok.any() else None


def _multi_goal_cells(geo: _SceneGeodesics, kind: str, cfg: EpisodeConfig, rng) -> list[np.ndarray] | None:
    cells = [geo.start_cells[rng.integers(len(geo.start_cells))]]
    for _ in range(MULTI_GOAL_COUNTS[kind] - 1):
        nxt = _next_intermediate(geo, cells, cfg, rng)
        if nxt is None:
            return None
        cells.append(nxt)
    final = _final_goal(geo, cells, cfg, rng)
    return None if final is None else cells + [final]


def _episode_from_cells(geo: _SceneGeodesics, cells: list, kind: str, scene_id: int, index: int, rng) -> Episode:
    xy = np.stack([geo.position(c) for c in cells])
    legs = np.array([geo.field(a)[b[0], b[1]] for a, b in zip(cells[:-1], cells[1:])], np.float32)
    if kind in MULTI_GOAL_COUNTS:
        yaw0 = math.atan2(xy[1, 1] - xy[0, 1], xy[1, 0] - xy[0, 0])
    else:
        yaw0 = rng.uniform(-math.pi, math.pi)
    goal_yaw = rng.uniform(-math.pi, math.pi, size=len(cells) - 1)
    return Episode(
        episode_id=f"s{scene_id:05d}_{kind}_{index:04d}", scene_id=scene_id,
        start=np.array([xy[0, 0], xy[0, 1], yaw0], np.float32),
        goals=np.concatenate([xy[1:], goal_yaw[:, None]], axis=1).astype(np.float32), geodesic=legs,
    )


def sample_episodes(scene: Scene, kind: str, count: int, rng: np.random.Generator,
                    cfg: EpisodeConfig = EpisodeConfig()) -> list[Episode]:
    """`count` episodes of `kind` in one scene (numpy host arrays), drawn with `rng`.

    Raises ValueError when the scene cannot hold the kind within `cfg.max_tries` attempts
    (e.g. a room too small for 5–10 m legs).
    """
    check_kind(kind)
    if count < 0:
        raise ValueError(f"count must be non-negative, got {count}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
    if np.asarray(scene.free).ndim != 2:
        raise ValueError("sample_episodes takes one scene, not a bank; use scene_at(bank, i)")
    geo = _SceneGeodesics(scene, cfg)
    if not geo.goal_ok.any():
        raise ValueError(f"scene {int(scene.scene_id)} has no cell {cfg.goal_clearance} m clear of obstacles")
    scene_id = int(scene.scene_id)
    return [_sample_one(geo, kind, cfg, scene_id, i, rng) for i in range(count)]


def _sample_one(geo: _SceneGeodesics, kind: str, cfg: EpisodeConfig, scene_id: int, index: int, rng) -> Episode:
    for _ in range(cfg.max_tries):
        geo.forget()
        if kind in ONE_GOAL_RANGES:
            cells = _one_goal_cells(geo, kind, rng)
        else:
            cells = _multi_goal_cells(geo, kind, cfg, rng)
        if cells is not None:
            return _episode_from_cells(geo, cells, kind, scene_id, index, rng)
    raise ValueError(f"scene {scene_id}: no {kind} episode found in {cfg.max_tries} tries; "
                     "the scene is too small or cluttered for this kind")


# -- datasets -----------------------------------------------------------------------------------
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
    from memonav_jax.env.scenes import generate_scene  # only needed when given ids

    return [generate_scene(int(i), num_boxes) for i in items]


def _interleave(per_scene: list[list[Episode]]) -> list[Episode]:
    longest = max((len(e) for e in per_scene), default=0)
    return [eps[i] for i in range(longest) for eps in per_scene if i < len(eps)]


def make_dataset(bank_or_scene_ids, kind: str, count: int, seed: int, split: str = "train",
                 num_boxes: int = DEFAULT_NUM_BOXES, cfg: EpisodeConfig = EpisodeConfig(),
                 progress: bool = False) -> dict:
    """A JSON-ready dataset dict of `count` episodes of `kind`, spread evenly over the scenes.

    bank_or_scene_ids: a `Scene` bank (leading axis S), a list of `Scene`s, or a list of scene
    ids (built with `scenes.generate_scene(id, num_boxes)`).  Each scene draws from its own
    generator seeded by (seed, scene_id, kind), so a scene's episodes do not depend on the others.
    """
    check_kind(kind)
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
    return {"format": FORMAT, "version": VERSION, "split": split, "kind": kind, "num_boxes": int(scenes[0].num_boxes),
            "seed": int(seed), "episodes": [episode_to_json(e) for e in _interleave(per_scene)]}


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


def _check_points_free(episode: Episode, free: np.ndarray) -> np.ndarray:
    """(k + 1, 2) cells of the start and goals; EpisodeError if one is blocked or off the grid."""
    cells = cell_of(episode.points())
    names = ["start"] + [f"goal {k}" for k in range(episode.num_goals)]
    for name, cell, xy in zip(names, cells, episode.points()):
        on_grid = np.all((cell >= 0) & (cell < np.array(free.shape)))
        if not on_grid or not free[cell[0], cell[1]]:
            raise EpisodeError(f"episode {episode.episode_id}: {name} at ({xy[0]:.2f}, {xy[1]:.2f}) is inside an "
                               f"obstacle or outside the navigable area of scene {episode.scene_id}")
    return cells


def _check_geodesics(episodes: list[Episode], scene: Scene, tolerance: float) -> None:
    """Recomputes every leg of `episodes` (all in `scene`) and compares with the recorded ones."""
    free = np.asarray(scene.free, bool)
    cells = [_check_points_free(e, free) for e in episodes]
    graph = grid_graph(free)
    goal_cells = np.concatenate([c[1:] for c in cells])
    limit = float(max(np.max(e.geodesic) for e in episodes)) + tolerance + 1.0
    fields = distance_fields_reference(free, goal_cells, graph=graph, limit=limit)
    offset = 0
    for e, c in zip(episodes, cells):
        for k in range(e.num_goals):
            d = float(fields[offset + k][c[k][0], c[k][1]])
            _check_leg(e, k, d, free, c, graph)
        offset += e.num_goals


def _check_leg(e: Episode, k: int, d: float, free, cells, graph) -> None:
    where = "the start" if k == 0 else f"goal {k - 1}"
    if not np.isfinite(d):
        d = float(distance_fields_reference(free, cells[k + 1][None], graph=graph)[0][cells[k][0], cells[k][1]])
    if not np.isfinite(d):
        raise EpisodeError(f"episode {e.episode_id}: goal {k} is unreachable from {where} (infinite geodesic)")
    if abs(d - float(e.geodesic[k])) > GEODESIC_TOLERANCE:
        raise EpisodeError(f"episode {e.episode_id}: recorded geodesic {float(e.geodesic[k]):.2f} m of leg {k} "
                           f"disagrees with the recomputed {d:.2f} m (tolerance {GEODESIC_TOLERANCE} m)")


def load_dataset(path: str, scenes_lookup: Callable[[int], Scene | None] | Mapping[int, Scene],
                 check_geodesic: bool = True) -> list[Episode]:
    """Reads and validates a dataset file; returns its episodes in file order.

    scenes_lookup: scene id → `Scene` (a callable that returns None or raises for unknown ids,
    or a mapping).  Raises EpisodeError for bad JSON, a wrong format, version or kind, a
    malformed record (or a goal count other than the kind's), an unknown scene, a start or goal outside the free cells, an unreachable goal, or a
    recorded leg geodesic more than 0.3 m from the recomputed one (skipped if not check_geodesic).
    """
    data = _read_header(path)
    episodes = [episode_from_json(r) for r in data["episodes"]]
    expected_goals = num_goals_of(data["kind"])
    for e in episodes:
        if e.num_goals != expected_goals:
            raise EpisodeError(f"episode {e.episode_id}: {e.num_goals} goals, but kind {data['kind']} has {expected_goals}")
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
                _check_points_free(e, np.asarray(scene.free, bool))
    return episodes


# -- device pools -------------------------------------------------------------------------------
@struct.dataclass
class EpisodePool:
    """P episodes on device, padded to K goals (G = grid size).

    scene_index: (P,) int32 index into the scene bank the pool was built for.
    start: (P, 3) float32 [x, y, yaw].  goals: (P, K, 3) float32, padded by repeating the last goal.
    num_goals: (P,) int32.  leg_geodesic: (P, K) float32 metres, 0 on padded legs.
    fields: (P, K, G, G) float16 distance field (metres, inf blocked) to each goal; float16 halves
      the memory (a 1000 × 4-goal pool is 205 MB) at a resolution of ≤ 1.6 cm below 16 m.
    """

    scene_index: jnp.ndarray
    start: jnp.ndarray
    goals: jnp.ndarray
    num_goals: jnp.ndarray
    leg_geodesic: jnp.ndarray
    fields: jnp.ndarray

    @property
    def size(self) -> int:
        return int(self.num_goals.shape[0])


@jax.jit
def _fields_of_pairs(free_bank: jnp.ndarray, scene_index: jnp.ndarray, cells: jnp.ndarray) -> jnp.ndarray:
    """(N, G, G) float16 field of goal cell `cells[n]` (N, 2) in scene `scene_index[n]` (N,)."""
    one = lambda s, c: distance_fields(free_bank[s], c[None])[0]
    return jax.vmap(one)(scene_index, cells).astype(jnp.float16)


def _pool_arrays(episodes: list[Episode], scene_index_of: Mapping[int, int], num_scenes: int, max_goals: int):
    """Host arrays of the pool (without fields) and the flat (episode, goal) → pair index."""
    p = len(episodes)
    arrays = dict(scene_index=np.zeros(p, np.int32), start=np.zeros((p, 3), np.float32),
                  goals=np.zeros((p, max_goals, 3), np.float32), num_goals=np.zeros(p, np.int32),
                  leg_geodesic=np.zeros((p, max_goals), np.float32))
    pair_of = np.zeros((p, max_goals), np.int64)
    pair = 0
    for n, e in enumerate(episodes):
        if e.scene_id not in scene_index_of:
            raise ValueError(f"episode {e.episode_id}: scene id {e.scene_id} is not in scene_index_of")
        s = int(scene_index_of[e.scene_id])
        if not 0 <= s < num_scenes:
            raise ValueError(f"episode {e.episode_id}: scene index {s} is outside the bank of {num_scenes} scenes")
        k = e.num_goals
        if k > max_goals:
            raise ValueError(f"episode {e.episode_id} has {k} goals but max_goals={max_goals}; raise max_goals")
        arrays["scene_index"][n], arrays["start"][n], arrays["num_goals"][n] = s, e.start, k
        arrays["goals"][n] = np.concatenate([e.goals, np.repeat(e.goals[-1:], max_goals - k, axis=0)])
        arrays["leg_geodesic"][n, :k] = e.geodesic
        pair_of[n] = pair + np.minimum(np.arange(max_goals), k - 1)
        pair += k
    return arrays, pair_of


def _host_fields_of_pairs(free_bank: np.ndarray, scene_index: np.ndarray, cells: np.ndarray) -> jnp.ndarray:
    """`_fields_of_pairs` by scipy Dijkstra, one scene at a time (faster on a CPU backend)."""
    out = np.empty((len(cells),) + free_bank.shape[1:], np.float16)
    for s in np.unique(scene_index):
        rows = np.flatnonzero(scene_index == s)
        out[rows] = distance_fields_reference(free_bank[s], cells[rows]).astype(np.float16)
    return jnp.asarray(out)


def _device_fields(free_bank: np.ndarray, scene_index: np.ndarray, cells: np.ndarray, chunk: int) -> jnp.ndarray:
    """`_fields_of_pairs` in chunks of `chunk` pairs (one compiled shape; the last chunk padded)."""
    free_bank = jnp.asarray(free_bank)
    parts = []
    for lo in range(0, len(cells), chunk):
        pad = max(0, lo + chunk - len(cells))
        s = np.concatenate([scene_index[lo:lo + chunk], np.repeat(scene_index[-1:], pad)])
        c = np.concatenate([cells[lo:lo + chunk], np.repeat(cells[-1:], pad, axis=0)])
        parts.append(_fields_of_pairs(free_bank, jnp.asarray(s, jnp.int32), jnp.asarray(c, jnp.int32))[:chunk - pad])
    return jnp.concatenate(parts)


def build_pool(episodes: Sequence[Episode], scene_index_of: Mapping[int, int], bank: Scene, max_goals: int,
               chunk: int = 128, method: str = "auto") -> EpisodePool:
    """Device `EpisodePool` of `episodes` with the distance field of every goal.

    scene_index_of: scene id → index of that scene in `bank` (a `Scene` bank, leading axis S).
    max_goals: K, at least the most goals of any episode.  method: "jax" (`distance_fields`,
    vmapped `chunk` goals at a time), "host" (`distance_fields_reference`), or "auto" ("host" on
    a CPU backend, where Dijkstra is faster, else "jax"); both give the same fields.
    """
    if not episodes:
        raise ValueError("build_pool needs at least one episode")
    if max_goals < 1 or chunk < 1:
        raise ValueError(f"max_goals and chunk must be at least 1, got {max_goals} and {chunk}")
    if method not in ("auto", "jax", "host"):
        raise ValueError(f"method must be 'auto', 'jax' or 'host', got {method!r}")
    free_bank = np.asarray(bank.free, bool)
    if free_bank.ndim != 3:
        raise ValueError(f"bank must be a Scene bank with free (S, G, G), got free shape {free_bank.shape}")
    arrays, pair_of = _pool_arrays(list(episodes), scene_index_of, free_bank.shape[0], max_goals)
    pair_scene = np.concatenate([np.full(e.num_goals, arrays["scene_index"][n]) for n, e in enumerate(episodes)])
    pair_cells = np.concatenate([cell_of(e.goals[:, :2]) for e in episodes]).astype(np.int32)
    if method == "auto":
        method = "host" if jax.default_backend() == "cpu" else "jax"
    if method == "host":
        fields = _host_fields_of_pairs(free_bank, pair_scene, pair_cells)
    else:
        fields = _device_fields(free_bank, pair_scene, pair_cells, chunk)
    return EpisodePool(**{k: jnp.asarray(v) for k, v in arrays.items()}, fields=fields[jnp.asarray(pair_of)])


def sample_pool(bank: Scene, kind: str, count: int, seed: int, max_goals: int | None = None,
                cfg: EpisodeConfig = EpisodeConfig()) -> tuple[list[Episode], EpisodePool]:
    """Samples `count` training episodes of `kind` over the scenes of `bank` and builds their pool.

    Returns (episodes, pool); `max_goals` defaults to the kind's goal count (raise it to
    concatenate pools of different kinds).
    """
    dataset = make_dataset(bank, kind, count, seed, split="train", cfg=cfg)
    episodes = [episode_from_json(r) for r in dataset["episodes"]]
    ids = np.asarray(bank.scene_id).reshape(-1)
    scene_index_of = {int(sid): i for i, sid in enumerate(ids)}
    pool = build_pool(episodes, scene_index_of, bank, num_goals_of(kind) if max_goals is None else max_goals)
    return episodes, pool
