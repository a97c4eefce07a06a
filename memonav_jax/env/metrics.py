"""The paper's navigation metrics, per episode and summarised with 95 % confidence intervals.

Per episode, with K goals (MemoNav CVPR 2024, "Evaluation Metrics"; REFERENCE.md §11):

  p   path length walked: the sum of the agent's per-step Euclidean displacements.
  l   shortest path through all goals in order: the sum of the geodesic legs
      start→g1, g1→g2, …, g(K-1)→gK.
  SR  1 when every goal was reached, else 0 (1-goal: habitat ``Success``).
  SPL SR · l / max(p, l)                      (habitat SPL; the 1-goal metric)
  PR  goals reached / K                       (the paper's progress; equals SR when K = 1)
  PPL PR · l / max(p, l)                      (the paper's definition, from MultiON)
  reference_ppl  PR · d1 / max(p, d1), d1 = the first leg only.  This is what the reference
      code logs as "spl" on multi-goal runs (habitat SPL reads the goal distance at reset, when
      the goal index is 0).  It is a different number from PPL and is reported under its own name.

A ratio l / max(p, l) that is 0/0 or ∞/∞ counts as 0 (habitat counts a NaN SPL as 0).  For
K = 1, SPL = PPL = reference_ppl and SR = PR.

Host side: `EpisodeRecord` (one finished episode) → `summarise` (means, CIs) → `markdown_table`.
Jittable: the per-episode formulas accept numpy or jax arrays (jax in → jax out); `NavEnv` and
the batch evaluation compute their episode measures with them.

STOP diagnostics (is STOP called because the goal is in view, or by a clock?): `StopTally` holds
per-env sums that a jitted loop accumulates step by step (`tally_stops`); `stop_summary` turns them
into slash-namespaced scalars; `stop_diagnostics` does both for (T, B) arrays of a training stage;
`per_action_accuracy` is the imitation stages' accuracy per expert action.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections.abc import Mapping, Sequence
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

PER_EPISODE_KEYS = ("sr", "spl", "pr", "ppl", "reference_ppl", "steps", "path_length",
                    "shortest_path", "goals_reached")
DEFAULT_COLUMNS = (("SR / PR", "pr"), ("SPL / PPL", "ppl"))
PERCENT_KEYS = frozenset({"sr", "spl", "pr", "ppl", "reference_ppl"})
ACTION_NAMES = ("stop", "forward", "left", "right")  # the env's action ids 0..3
DISTANCE_EDGES = (0.5, 1.0, 2.0)  # metres; the buckets < 0.5, 0.5–1, 1–2, ≥ 2 of P(STOP)
DISTANCE_BUCKETS = ("lt_0.5m", "0.5_1m", "1_2m", "gt_2m")
STOP_PERCENTILES = (5, 50, 95)


# ----------------------------------------------------------------------------- settings


@dataclasses.dataclass(frozen=True)
class SummaryConfig:
    """How `summarise` computes confidence intervals.

    ci_method: "normal" (mean ± z·std/√n, std with ddof 1) or "bootstrap" (percentile interval
      of the means of ``bootstrap_samples`` resamples drawn with ``seed``).
    confidence: two-sided level; 0.95 gives z = 1.95996.
    """

    ci_method: Literal["normal", "bootstrap"] = "normal"
    confidence: float = 0.95
    bootstrap_samples: int = 1000
    seed: int = 0

    def __post_init__(self):
        if self.ci_method not in ("normal", "bootstrap"):
            raise ValueError(f"ci_method must be 'normal' or 'bootstrap', got {self.ci_method!r}")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must lie in (0, 1), e.g. 0.95; got {self.confidence}")
        if self.bootstrap_samples < 1:
            raise ValueError(f"bootstrap_samples must be at least 1, got {self.bootstrap_samples}")


# ----------------------------------------------------------------------------- episode inputs


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode (host side).

    num_goals: K ≥ 1.
    goals_reached: 0..K, goals reached in order.
    path_length: p in metres (sum of per-step Euclidean displacements).
    leg_lengths: K geodesic distances in metres: start→g1, g1→g2, ...
    steps: actions taken.
    dataset: name of the episode set (e.g. "1-goal hard"), used by `summarise_by_dataset`.
    success: optional flag; derived as goals_reached == num_goals when left None, and checked
      against that when given.
    """

    num_goals: int
    goals_reached: int
    path_length: float
    leg_lengths: tuple[float, ...]
    steps: int = 0
    dataset: str = ""
    success: bool | None = None

    def __post_init__(self):
        _check_record(self)
        object.__setattr__(self, "leg_lengths", tuple(float(x) for x in self.leg_lengths))
        object.__setattr__(self, "success", self.goals_reached == self.num_goals)


def _check_record(record: EpisodeRecord) -> None:
    k, reached = record.num_goals, record.goals_reached
    if k < 1:
        raise ValueError(f"num_goals must be at least 1, got {k}")
    if not 0 <= reached <= k:
        raise ValueError(f"goals_reached must lie in 0..num_goals={k}, got {reached}")
    if len(record.leg_lengths) != k:
        raise ValueError(f"leg_lengths needs one geodesic distance per goal ({k}), "
                         f"got {len(record.leg_lengths)}")
    if any(not leg >= 0 for leg in record.leg_lengths):
        raise ValueError(f"leg_lengths must be non-negative (not NaN), got {record.leg_lengths}")
    if not (math.isfinite(record.path_length) and record.path_length >= 0):
        raise ValueError(f"path_length must be finite and non-negative, got {record.path_length}")
    if record.steps < 0:
        raise ValueError(f"steps must be non-negative, got {record.steps}")
    if record.success is not None and bool(record.success) != (reached == k):
        raise ValueError(f"success={record.success} contradicts goals_reached={reached} of {k}")


@struct.dataclass
class EpisodeBatch:
    """E episodes as arrays (numpy or jax); legs zero-padded to the largest goal count G.

    num_goals:     (E,) int.
    goals_reached: (E,) int.
    path_length:   (E,) float, metres.
    leg_lengths:   (E, G) float, metres; entries at index ≥ num_goals are ignored.
    steps:         (E,) int.
    """

    num_goals: np.ndarray
    goals_reached: np.ndarray
    path_length: np.ndarray
    leg_lengths: np.ndarray
    steps: np.ndarray


def batch_from_records(records: Sequence[EpisodeRecord]) -> EpisodeBatch:
    """Stacks host records into a float64 numpy `EpisodeBatch` of E = len(records)."""
    if len(records) == 0:
        raise ValueError("no episode records given; evaluate at least one episode")
    if not all(isinstance(r, EpisodeRecord) for r in records):
        raise ValueError("records must all be EpisodeRecord instances")
    width = max(r.num_goals for r in records)
    legs = np.zeros((len(records), width), np.float64)
    for row, record in enumerate(records):
        legs[row, : record.num_goals] = record.leg_lengths
    return EpisodeBatch(
        num_goals=np.array([r.num_goals for r in records], np.int64),
        goals_reached=np.array([r.goals_reached for r in records], np.int64),
        path_length=np.array([r.path_length for r in records], np.float64),
        leg_lengths=legs,
        steps=np.array([r.steps for r in records], np.int64),
    )


# ----------------------------------------------------------------------------- formulas


def _xp(*arrays):
    """jax.numpy when any input is a jax array (or tracer), else numpy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def path_efficiency(shortest, path):
    """l / max(p, l) per episode, 0 where that is 0/0 or ∞/∞.  (E,), (E,) → (E,)."""
    xp = _xp(shortest, path)
    shortest, path = xp.asarray(shortest), xp.asarray(path)
    denominator = xp.maximum(path, shortest)
    positive = denominator > 0
    with np.errstate(invalid="ignore"):  # ∞/∞ in numpy; set to 0 below
        ratio = xp.where(positive, shortest / xp.where(positive, denominator, 1.0), 0.0)
    return xp.where(xp.isnan(ratio), 0.0, ratio)


def spl(success, shortest, path):
    """Success weighted by path length (habitat): success · l / max(p, l).  (E,) each → (E,)."""
    efficiency = path_efficiency(shortest, path)
    return _xp(success, efficiency).asarray(success).astype(efficiency.dtype) * efficiency


def progress(goals_reached, num_goals):
    """PR per episode: goals reached / number of goals.  (E,), (E,) → (E,) float."""
    xp = _xp(goals_reached, num_goals)
    return xp.asarray(goals_reached) / xp.asarray(num_goals)


def shortest_path_through_goals(leg_lengths, num_goals):
    """l = sum of the first num_goals legs.  (E, G), (E,) → (E,)."""
    xp = _xp(leg_lengths, num_goals)
    legs = xp.asarray(leg_lengths)
    used = xp.arange(legs.shape[-1]) < xp.asarray(num_goals)[..., None]
    return xp.where(used, legs, 0.0).sum(axis=-1)


def ppl(progress_value, leg_lengths, num_goals, path):
    """The paper's PPL per episode: PR · l / max(p, l), l = all legs.  (E,), (E, G), (E,), (E,) → (E,)."""
    shortest = shortest_path_through_goals(leg_lengths, num_goals)
    return progress_value * path_efficiency(shortest, path)


def reference_ppl(progress_value, first_leg, path):
    """The reference code's multi-goal "spl": PR · d1 / max(p, d1), d1 = start→first goal.

    Not the paper's PPL (see the module docstring).  (E,), (E,), (E,) → (E,).
    """
    return progress_value * path_efficiency(first_leg, path)


def episode_metrics(batch: EpisodeBatch) -> dict:
    """Per-episode metrics {key: (E,) array} for every key in PER_EPISODE_KEYS."""
    xp = _xp(batch.num_goals, batch.leg_lengths, batch.path_length)
    pr = progress(batch.goals_reached, batch.num_goals)
    success = xp.asarray(batch.goals_reached) == xp.asarray(batch.num_goals)
    shortest = shortest_path_through_goals(batch.leg_lengths, batch.num_goals)
    return dict(
        sr=success.astype(pr.dtype),
        spl=spl(success, shortest, batch.path_length),
        pr=pr,
        ppl=ppl(pr, batch.leg_lengths, batch.num_goals, batch.path_length),
        reference_ppl=reference_ppl(pr, xp.asarray(batch.leg_lengths)[..., 0], batch.path_length),
        steps=xp.asarray(batch.steps),
        path_length=xp.asarray(batch.path_length),
        shortest_path=shortest,
        goals_reached=xp.asarray(batch.goals_reached),
    )


# ----------------------------------------------------------------------------- STOP diagnostics


@struct.dataclass
class StopTally:
    """Per-env STOP sums over the steps of an episode (B envs; numpy or jax arrays).

    calls:          (B,) int, STOP actions chosen.
    hits:           (B,) int, STOP actions chosen within the success radius of the current goal.
    came_within:    (B,) bool, the agent stood within the radius at some step.
    stopped_within: (B,) bool, it chose STOP at such a step.
    bucket_steps:   (B, 4) int, steps per distance bucket (`DISTANCE_BUCKETS`).
    bucket_p_stop:  (B, 4) float, the policy's P(STOP) summed over those steps.
    bucket_stops:   (B, 4) int, STOP actions chosen in those steps.
    bucket_closeness: (B, 4) float, the target-distance head's estimate of max(1 − d/2, 0) summed
                    over those steps (0 where no estimate is given, e.g. the expert).
    """

    calls: np.ndarray
    hits: np.ndarray
    came_within: np.ndarray
    stopped_within: np.ndarray
    bucket_steps: np.ndarray
    bucket_p_stop: np.ndarray
    bucket_stops: np.ndarray
    bucket_closeness: np.ndarray


def empty_stop_tally(num_envs: int, xp=jnp) -> StopTally:
    """Zero sums for `num_envs` envs (jax arrays for a scan carry, or numpy with xp=np)."""
    counts = xp.zeros((num_envs,), xp.int32)
    flags = xp.zeros((num_envs,), bool)
    buckets = xp.zeros((num_envs, len(DISTANCE_BUCKETS)), xp.int32)
    sums = buckets.astype(xp.float32)
    return StopTally(counts, counts, flags, flags, buckets, sums, buckets, sums)


def distance_buckets(distance):
    """One-hot distance bucket per entry: (...) metres → (..., 4) bool (< 0.5, 0.5–1, 1–2, ≥ 2 m)."""
    xp = _xp(distance)
    index = xp.digitize(xp.asarray(distance), xp.asarray(DISTANCE_EDGES))
    return index[..., None] == xp.arange(len(DISTANCE_BUCKETS))


def tally_stops(tally: StopTally, stop_prob, stopped, distance, success_radius: float, valid,
                closeness=None) -> StopTally:
    """Adds one step of B envs: P(STOP) (B,), STOP chosen (B,) bool, geodesic distance to the current
    goal where the action was chosen (B,) metres, (B,) bool `valid` (steps of a running episode) and
    optionally the target-distance head's estimate (B,) in [0, 1] (None adds 0)."""
    xp = _xp(tally.calls, stop_prob, distance)
    if closeness is None:
        closeness = xp.zeros(xp.shape(stop_prob), xp.float32)
    valid = xp.asarray(valid, bool)
    chosen = xp.asarray(stopped, bool) & valid
    within = (xp.asarray(distance) < success_radius) & valid
    bucket = distance_buckets(distance) & valid[..., None]
    return StopTally(
        calls=tally.calls + chosen,
        hits=tally.hits + (chosen & within),
        came_within=tally.came_within | within,
        stopped_within=tally.stopped_within | (chosen & within),
        bucket_steps=tally.bucket_steps + bucket,
        bucket_p_stop=tally.bucket_p_stop + xp.where(bucket, xp.asarray(stop_prob)[..., None], 0.0),
        bucket_stops=tally.bucket_stops + (bucket & chosen[..., None]),
        bucket_closeness=tally.bucket_closeness + xp.where(bucket, xp.asarray(closeness)[..., None], 0.0),
    )


def _ratio(numerator, denominator):
    """numerator / denominator, 0 where the denominator is 0 (the count keys tell those apart)."""
    xp = _xp(numerator, denominator)
    numerator, denominator = xp.asarray(numerator, xp.float32), xp.asarray(denominator, xp.float32)
    return xp.where(denominator > 0, numerator / xp.maximum(denominator, 1.0), 0.0)


def stop_summary(tally: StopTally, stop_distance, stop_mask) -> dict:
    """Scalars over all B envs of `tally` and the distances at which STOP was chosen.

    stop_distance: (N,) metres; stop_mask: (N,) bool, which entries count.  Returns, with every
    ratio 0 where its count is 0 (so the dict stays finite inside a training log):
      stop/precision   STOP calls within the radius / STOP calls;  stop/calls the denominator.
      stop/recall      envs that chose STOP within the radius / envs that came within it;
                       stop/near the denominator.
      stop/p_stop_<b>  mean policy P(STOP) over the steps of distance bucket <b>;
      stop/freq_<b>    share of those steps where STOP was chosen;  stop/steps_<b> their count.
      stop/closeness_<b>  mean target-distance head estimate over those steps (its label is
                       max(1 − d/2, 0): 0.75–1 below 0.5 m, 0.5–0.75, 0–0.5, 0 beyond 2 m);
      stop/distance_mean, stop/distance_p5, _p50, _p95   of the counted stop distances;
                       stop/stops their count.
    """
    xp = _xp(tally.calls, stop_distance)
    near = xp.sum(tally.came_within)
    out = {
        "stop/precision": _ratio(xp.sum(tally.hits), xp.sum(tally.calls)),
        "stop/calls": xp.sum(tally.calls),
        "stop/recall": _ratio(xp.sum(tally.stopped_within), near),
        "stop/near": near,
    }
    steps = xp.sum(tally.bucket_steps, axis=0)
    p_stop, stops = xp.sum(tally.bucket_p_stop, axis=0), xp.sum(tally.bucket_stops, axis=0)
    closeness = xp.sum(tally.bucket_closeness, axis=0)
    for i, name in enumerate(DISTANCE_BUCKETS):
        out[f"stop/p_stop_{name}"] = _ratio(p_stop[i], steps[i])
        out[f"stop/freq_{name}"] = _ratio(stops[i], steps[i])
        out[f"stop/steps_{name}"] = steps[i]
        out[f"stop/closeness_{name}"] = _ratio(closeness[i], steps[i])
    out.update(stop_distance_stats(stop_distance, stop_mask))
    return out


def stop_distance_stats(stop_distance, stop_mask) -> dict:
    """Mean and `STOP_PERCENTILES` (linear interpolation) of the (N,) distances where (N,) `stop_mask`;
    all 0 when no entry counts."""
    xp = _xp(stop_distance, stop_mask)
    mask = xp.asarray(stop_mask, bool)
    count = xp.sum(mask)
    masked = xp.where(mask, xp.asarray(stop_distance, xp.float32), xp.nan)
    some = count > 0
    filled = xp.where(some, masked, 0.0)  # all-NaN input would warn (numpy) and give NaN
    out = {"stop/stops": count,
           "stop/distance_mean": xp.where(some, xp.nansum(filled) / xp.maximum(count, 1), 0.0)}
    for q, value in zip(STOP_PERCENTILES, xp.nanpercentile(filled, xp.asarray(STOP_PERCENTILES))):
        out[f"stop/distance_p{q}"] = xp.where(some, value, 0.0)
    return out


def stop_diagnostics(stop_prob, stopped, distance, success_radius: float, valid, closeness=None) -> dict:
    """The `stop_summary` scalars of a (T, B) training segment.

    stop_prob: (T, B) policy P(STOP); stopped: (T, B) bool, STOP chosen; distance: (T, B) geodesic
    metres to the current goal where the action was chosen; valid: (T, B) bool, steps that count;
    closeness: optional (T, B) target-distance head estimate.  Recall counts each env column as one
    episode (exact when no env starts a new episode inside the segment); the stop distances are those
    of every valid STOP call.  Jittable.
    """
    arrays = (("stop_prob", stop_prob), ("stopped", stopped), ("distance", distance), ("valid", valid))
    if closeness is not None:
        arrays += (("closeness", closeness),)
    shapes = {name: np.shape(x) for name, x in arrays}
    if len(set(shapes.values())) != 1 or len(shapes["stop_prob"]) != 2:
        raise ValueError(f"stop_diagnostics needs (T, B) arrays of one shape, got {shapes}")
    xp = _xp(stop_prob, stopped, distance, valid)
    per_step = tally_stops(empty_stop_tally(shapes["stop_prob"][1], xp), stop_prob, stopped, distance,
                           success_radius, valid, closeness)  # every field broadcast to (T, B, ...)
    tally = jax.tree.map(lambda x: x.any(axis=0) if x.dtype == bool else x.sum(axis=0), per_step)
    chosen = xp.asarray(stopped, bool) & xp.asarray(valid, bool)
    return stop_summary(tally, xp.asarray(distance).reshape(-1), chosen.reshape(-1))


def per_action_accuracy(logits, labels, valid) -> dict:
    """Argmax accuracy per expert label: {"acc/stop", "acc/forward", "acc/left", "acc/right"}.

    logits: (T, B, 4); labels: (T, B) int action ids; valid: (T, B) bool, steps that count.  Each
    value is (valid steps labelled a whose argmax is a) / (valid steps labelled a), 0 when none is.
    """
    if np.shape(logits)[-1] != len(ACTION_NAMES) or np.shape(logits)[:-1] != np.shape(labels) \
            or np.shape(labels) != np.shape(valid):
        raise ValueError(f"per_action_accuracy needs logits (T, B, {len(ACTION_NAMES)}), labels and valid (T, B); "
                         f"got {np.shape(logits)}, {np.shape(labels)}, {np.shape(valid)}")
    xp = _xp(logits, labels, valid)
    labels, valid = xp.asarray(labels), xp.asarray(valid, bool)
    correct = (xp.argmax(xp.asarray(logits), axis=-1) == labels) & valid
    return {f"acc/{name}": _ratio(xp.sum(correct & (labels == a)), xp.sum(valid & (labels == a)))
            for a, name in enumerate(ACTION_NAMES)}


def change_accuracy(logits, labels, fed_actions, episode_start) -> dict:
    """Accuracy where the label differs from the previous action the policy was fed: the steps
    that a copy of the previous action gets wrong (a copycat's blind spot).

    logits (T, B, 4); labels (T, B) int; fed_actions (T, B) int, the action executed at each step
    (fed to the policy at the next one); episode_start (T, B) bool.  Steps 1..T−1 that do not start
    an episode count.  -> {"acc/change": accuracy on them (0 when none), "change_share": their share
    of the counted steps}.
    """
    if np.shape(labels) != np.shape(fed_actions) or np.shape(labels) != np.shape(episode_start) \
            or np.shape(logits)[:-1] != np.shape(labels):
        raise ValueError(f"change_accuracy needs logits (T, B, A), labels, fed_actions and episode_start (T, B); "
                         f"got {np.shape(logits)}, {np.shape(labels)}, {np.shape(fed_actions)}, "
                         f"{np.shape(episode_start)}")
    xp = _xp(logits, labels, fed_actions)
    labels, fed = xp.asarray(labels)[1:], xp.asarray(fed_actions)[:-1]
    counted = ~xp.asarray(episode_start, bool)[1:]
    changed = counted & (labels != fed)
    correct = (xp.argmax(xp.asarray(logits)[1:], axis=-1) == labels) & changed
    return {"acc/change": _ratio(xp.sum(correct), xp.sum(changed)),
            "change_share": _ratio(xp.sum(changed), xp.sum(counted))}


def records_from_batch(batch: EpisodeBatch, dataset: str = "") -> list[EpisodeRecord]:
    """Host records (validated) from an `EpisodeBatch` of E episodes."""
    host = jax.tree.map(np.asarray, batch)
    return [EpisodeRecord(num_goals=int(k), goals_reached=int(r), path_length=float(p),
                          leg_lengths=tuple(legs[: int(k)]), steps=int(s), dataset=dataset)
            for k, r, p, legs, s in zip(host.num_goals, host.goals_reached, host.path_length,
                                        host.leg_lengths, host.steps)]


# ----------------------------------------------------------------------------- summaries


def mean_interval(values, config: SummaryConfig = SummaryConfig(),
                  bounds: tuple[float, float] = (-math.inf, math.inf)) -> tuple[float, float, float]:
    """(mean, low, high) of a (n,) sample; the interval is NaN for n < 2 under "normal".

    bounds: the range the metric can take (e.g. (0, 1) for a rate); the normal interval is
    clipped to it, so a success rate of 0.2 % never gets a negative lower end.
    """
    values = np.asarray(values, np.float64)
    if values.ndim != 1 or values.size == 0:
        raise ValueError(f"values must be a non-empty 1-D array, got shape {values.shape}")
    mean = float(values.mean())
    if config.ci_method == "bootstrap":
        return (mean, *_bootstrap_interval(values, config))
    if values.size < 2:
        return mean, math.nan, math.nan
    z = statistics.NormalDist().inv_cdf(0.5 + config.confidence / 2)
    half = z * float(values.std(ddof=1)) / math.sqrt(values.size)
    return mean, max(mean - half, bounds[0]), min(mean + half, bounds[1])


def _bootstrap_interval(values: np.ndarray, config: SummaryConfig) -> tuple[float, float]:
    rng = np.random.default_rng(config.seed)
    picks = rng.integers(0, values.size, size=(config.bootstrap_samples, values.size))
    means = values[picks].mean(axis=1)
    tail = 100 * (1 - config.confidence) / 2
    low, high = np.percentile(means, [tail, 100 - tail])
    return float(low), float(high)


def summarise(records: Sequence[EpisodeRecord] | EpisodeBatch,
              config: SummaryConfig = SummaryConfig()) -> dict:
    """Means and confidence intervals over E episodes (records, or an `EpisodeBatch`, which is
    validated episode by episode).

    Returns {"episodes": E, key: mean, key + "_lo": low, key + "_hi": high} for every key in
    PER_EPISODE_KEYS (rates in [0, 1], steps, metres); intervals are clipped to those ranges.
    """
    if not isinstance(config, SummaryConfig):
        raise ValueError(f"config must be a SummaryConfig, got {type(config).__name__}")
    if isinstance(records, EpisodeBatch):
        records = records_from_batch(records)
    per_episode = episode_metrics(batch_from_records(records))
    summary: dict = {"episodes": int(per_episode["sr"].shape[0])}
    for key in PER_EPISODE_KEYS:
        mean, low, high = mean_interval(per_episode[key], config, (0.0, 1.0) if key in PERCENT_KEYS else (0.0, math.inf))
        summary.update({key: mean, f"{key}_lo": low, f"{key}_hi": high})
    return summary


def summarise_by_dataset(records: Sequence[EpisodeRecord],
                         config: SummaryConfig = SummaryConfig()) -> dict[str, dict]:
    """{dataset name: `summarise` of its records}, in order of first appearance."""
    groups: dict[str, list[EpisodeRecord]] = {}
    for record in records:
        groups.setdefault(record.dataset, []).append(record)
    if not groups:
        raise ValueError("no episode records given; evaluate at least one episode")
    return {name: summarise(group, config) for name, group in groups.items()}


def markdown_table(rows: Mapping[str, Mapping], columns: Sequence[tuple[str, str]] = DEFAULT_COLUMNS,
                   percent: bool = True, digits: int = 1) -> str:
    """A Markdown table: one row per dataset (name → `summarise` dict), cells "mean ± half-CI".

    columns: (header, summary key) pairs; the default SR / PR and SPL / PPL columns hold SR and
      SPL on 1-goal rows and PR and PPL on multi-goal rows (they coincide for one goal).
    percent: rates (sr, spl, pr, ppl, reference_ppl) ×100, as the paper reports them.
    """
    if not rows:
        raise ValueError("rows is empty; pass {dataset name: summarise(...)}")
    header = ["Dataset", "Episodes", *(title for title, _ in columns)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, summary in rows.items():
        missing = [key for _, key in columns if key not in summary]
        if missing:
            raise ValueError(f"row {name!r} has no {missing}; rows must come from summarise()")
        cells = [_cell(summary, key, percent, digits) for _, key in columns]
        lines.append("| " + " | ".join([name, str(summary.get("episodes", "")), *cells]) + " |")
    return "\n".join(lines)


def _cell(summary: Mapping, key: str, percent: bool, digits: int) -> str:
    scale = 100.0 if percent and key in PERCENT_KEYS else 1.0
    mean = scale * summary[key]
    low, high = summary.get(f"{key}_lo", math.nan), summary.get(f"{key}_hi", math.nan)
    if math.isnan(low) or math.isnan(high):
        return f"{mean:.{digits}f}"
    if math.isclose(high - summary[key], summary[key] - low, rel_tol=1e-9, abs_tol=1e-12):
        return f"{mean:.{digits}f} ± {scale * (high - low) / 2:.{digits}f}"
    return f"{mean:.{digits}f} [{scale * low:.{digits}f}, {scale * high:.{digits}f}]"  # clipped to the range


def stop_markdown_table(rows: Mapping[str, Mapping], digits: int = 2) -> str:
    """A Markdown table of STOP diagnostics: one row per dataset (name → dict with the
    `stop_summary` keys; a None value, a ratio without data, shows as "–")."""
    if not rows:
        raise ValueError("rows is empty; pass {dataset name: stop summary}")
    spans = " / ".join(("< 0.5", "0.5–1", "1–2", "> 2"))
    header = ["Dataset", "STOP precision", "STOP recall", f"P(STOP) {spans} m", f"STOP chosen {spans} m",
              "stop distance mean (p5 / p50 / p95) m", f"distance head {spans} m"]
    number = lambda value: "–" if value is None else f"{float(value):.{digits}f}"
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, summary in rows.items():
        missing = sorted({"stop/precision", "stop/recall", "stop/distance_mean"} - set(summary))
        if missing:
            raise ValueError(f"row {name!r} has no {missing}; rows must come from stop_summary()")
        by_bucket = lambda kind: " / ".join(number(summary.get(f"stop/{kind}_{b}")) for b in DISTANCE_BUCKETS)
        spread = " / ".join(number(summary[f"stop/distance_p{q}"]) for q in STOP_PERCENTILES)
        cells = [number(summary["stop/precision"]), number(summary["stop/recall"]), by_bucket("p_stop"),
                 by_bucket("freq"), f"{number(summary['stop/distance_mean'])} ({spread})", by_bucket("closeness")]
        lines.append("| " + " | ".join([name, *cells]) + " |")
    return "\n".join(lines)
