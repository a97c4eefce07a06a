"""`EpisodePool`: P episodes as device arrays with their distance fields, for `navenv` to gather
from at reset (fields are built here, never inside the env step)."""

from __future__ import annotations

from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from memonav_jax.env.episodes.dataset import check_episode_points, check_leg_length, make_dataset
from memonav_jax.env.episodes.episode import (
    Episode,
    EpisodeConfig,
    episode_from_json,
    num_goals_of,
)
from memonav_jax.env.geodesic import (
    distance_fields,
    distance_fields_reference,
)
from memonav_jax.env.scenes.occupancy import cell_of
from memonav_jax.env.scenes.scene import (
    Scene,
)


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
    Every episode is validated as `load_dataset` validates a file's: EpisodeError naming the
    episode for a non-finite coordinate, a start or goal outside the free cells of its scene, an
    unreachable goal or a recorded leg geodesic that disagrees with the fields.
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
    point_cells = [check_episode_points(e, free_bank[arrays["scene_index"][n]]) for n, e in enumerate(episodes)]
    pair_scene = np.concatenate([np.full(e.num_goals, arrays["scene_index"][n]) for n, e in enumerate(episodes)])
    pair_cells = np.concatenate([cell_of(e.goals[:, :2]) for e in episodes]).astype(np.int32)
    if method == "auto":
        method = "host" if jax.default_backend() == "cpu" else "jax"
    if method == "host":
        fields = _host_fields_of_pairs(free_bank, pair_scene, pair_cells)
    else:
        fields = _device_fields(free_bank, pair_scene, pair_cells, chunk)
    _check_legs(list(episodes), point_cells, fields)
    return EpisodePool(**{k: jnp.asarray(v) for k, v in arrays.items()}, fields=fields[jnp.asarray(pair_of)])


def _check_legs(episodes: list[Episode], point_cells: list[np.ndarray], fields: jnp.ndarray) -> None:
    """`check_leg_length` of every leg: the field of goal k (pairs in episode order) at point k."""
    pairs = np.concatenate([np.arange(e.num_goals) for e in episodes]) + np.repeat(
        np.cumsum([0] + [e.num_goals for e in episodes[:-1]]), [e.num_goals for e in episodes])
    at = np.concatenate([c[:-1] for c in point_cells])
    distances = np.asarray(jax.device_get(fields[jnp.asarray(pairs), jnp.asarray(at[:, 0]), jnp.asarray(at[:, 1])]),
                           np.float64)
    leg = 0
    for e in episodes:
        for k in range(e.num_goals):
            check_leg_length(e, k, float(distances[leg]))
            leg += 1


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
