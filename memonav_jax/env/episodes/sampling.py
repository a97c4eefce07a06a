"""Episode sampling on one scene by the paper's rules (kinds in `episode.py`)."""

from __future__ import annotations

import math

import numpy as np

from memonav_jax.env.episodes.episode import (
    MIXED_KINDS,
    MULTI_GOAL_COUNTS,
    ONE_GOAL_RANGES,
    Episode,
    EpisodeConfig,
    check_kind,
)
from memonav_jax.env.geodesic import (
    distance_fields_reference,
    grid_graph,
)
from memonav_jax.env.scenes.occupancy import blocked_cells
from memonav_jax.env.scenes.scene import (
    Scene,
    cell_centers,
)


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
    if kind in MIXED_KINDS:
        names, weights = zip(*MIXED_KINDS[kind].items())
        kind = names[rng.choice(len(names), p=np.asarray(weights) / np.sum(weights))]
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


