"""The episode record: kinds, the host `Episode`, its JSON form, and `EpisodeError`.

Kinds and the JSON format are described in the package docstring (`memonav_jax.env.episodes`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from flax import struct

FORMAT = "memonav_jax.episodes"
VERSION = 1
ONE_GOAL_RANGES = {
    "1goal_easy": (1.5, 3.0),
    "1goal_medium": (3.0, 5.0),
    "1goal_hard": (5.0, 10.0),
    "1goal_random": (1.5, 10.0),
}
MULTI_GOAL_COUNTS = {"2goal": 2, "3goal": 3, "4goal": 4}
# A mixed kind draws each episode's kind with these probabilities ("imitation": the training mix of
# the imitation stages, 1-goal episodes over the whole 1.5–10 m range and 2–4-goal episodes).
MIXED_KINDS = {"imitation": {"1goal_random": 0.5, "2goal": 1 / 6, "3goal": 1 / 6, "4goal": 1 / 6}}
KINDS = tuple(ONE_GOAL_RANGES) + tuple(MULTI_GOAL_COUNTS) + tuple(MIXED_KINDS)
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
    if kind in MIXED_KINDS:
        return max(num_goals_of(k) for k in MIXED_KINDS[kind])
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


