"""Navigation episodes: sampling by the paper's rules, JSON datasets, and device episode pools.

Modules: `episode.py` (kinds, the record, its JSON form), `sampling.py` (the paper's rules),
`dataset.py` (JSON files with validation), `pool.py` (device pools).  Their public API is
re-exported here.

An episode is a start pose and 1–4 goal poses in one scene.  Positions are occupancy-cell
centres; yaw is radians (left turns increase it).  A goal's yaw is the random heading at which
its goal image is rendered.

Kinds (REFERENCE.md §11, DESIGN.md "Episodes"):
  * ``1goal_easy`` / ``1goal_medium`` / ``1goal_hard``: one goal whose geodesic distance from the
    start is 1.5–3 / 3–5 / 5–10 m; ``1goal_random``: 1.5–10 m (the IL collection range).
    The start yaw is random.
  * ``imitation``: a training mix (`MIXED_KINDS`): each episode is ``1goal_random`` with
    probability 1/2, else ``2goal``, ``3goal`` or ``4goal``; pools pad to 4 goals.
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

from memonav_jax.env.episodes.dataset import load_dataset, make_dataset, save_dataset  # noqa: F401
from memonav_jax.env.episodes.episode import (
    FORMAT,
    GEODESIC_TOLERANCE,
    KINDS,
    MIXED_KINDS,
    MULTI_GOAL_COUNTS,
    ONE_GOAL_RANGES,
    VERSION,
    Episode,
    EpisodeConfig,
    EpisodeError,
    check_kind,
    episode_from_json,
    episode_to_json,
    num_goals_of,
)  # noqa: F401
from memonav_jax.env.episodes.pool import EpisodePool, build_pool, sample_pool  # noqa: F401
from memonav_jax.env.episodes.sampling import sample_episodes  # noqa: F401
