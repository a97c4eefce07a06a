"""Tests of memonav_jax.env.metrics on hand-computed episodes (arithmetic in the comments)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.env.metrics import (
    DISTANCE_BUCKETS,
    EpisodeRecord,
    SummaryConfig,
    batch_from_records,
    change_accuracy,
    episode_metrics,
    markdown_table,
    mean_interval,
    per_action_accuracy,
    records_from_batch,
    stop_diagnostics,
    stop_markdown_table,
    summarise,
    summarise_by_dataset,
)

Z95 = 1.959964  # two-sided 95 % normal quantile


def rec(num_goals, reached, path, legs, steps=0, dataset=""):
    return EpisodeRecord(num_goals, reached, path, tuple(legs), steps=steps, dataset=dataset)


# name: (record, expected sr, spl, pr, ppl, reference_ppl)
HAND_EPISODES = {
    # 1 goal reached, l = 4, p = 5: SPL = PPL = ref = 4 / max(5, 4) = 0.8
    "1g_success": (rec(1, 1, 5.0, [4.0], steps=30), 1, 0.8, 1, 0.8, 0.8),
    # 1 goal missed: everything weighted by success/progress 0 is 0
    "1g_failure": (rec(1, 0, 2.0, [3.0], steps=500), 0, 0.0, 0, 0.0, 0.0),
    # p = 1.5 < l = 2 (noise can shorten a walk): 2 / max(1.5, 2) = 1
    "1g_short_walk": (rec(1, 1, 1.5, [2.0], steps=6), 1, 1.0, 1, 1.0, 1.0),
    # start on the goal, no move: 0 / max(0, 0) is NaN, counted as 0 (habitat)
    "1g_zero_zero": (rec(1, 1, 0.0, [0.0], steps=1), 1, 0.0, 1, 0.0, 0.0),
    # 3 goals, 2 reached, legs 2 + 3 + 1 = 6, p = 8: PR = 2/3, PPL = 2/3 · 6/8 = 0.5,
    # ref = 2/3 · 2 / max(8, 2) = 1/6; not all reached so SR = SPL = 0
    "3g_partial": (rec(3, 2, 8.0, [2.0, 3.0, 1.0]), 0, 0.0, 2 / 3, 0.5, 1 / 6),
    # 2 goals both reached, l = 3 + 4 = 7, p = 10.5: PPL = SPL = 7 / 10.5 = 2/3, ref = 3 / 10.5 = 2/7
    "2g_success": (rec(2, 2, 10.5, [3.0, 4.0]), 1, 2 / 3, 1, 2 / 3, 2 / 7),
    # 4 goals, optimal walk p = l = 1+2+3+4 = 10: PPL = 1, ref = 1 / max(10, 1) = 0.1
    "4g_optimal": (rec(4, 4, 10.0, [1.0, 2.0, 3.0, 4.0]), 1, 1.0, 1, 1.0, 0.1),
    # unreachable second leg: l = ∞, ∞/∞ counts 0; ref = 1/2 · 1 / max(3, 1) = 1/6
    "2g_unreachable": (rec(2, 1, 3.0, [1.0, math.inf]), 0, 0.0, 0.5, 0.0, 1 / 6),
}


@pytest.fixture(scope="module")
def hand_batch():
    return batch_from_records([r for r, *_ in HAND_EPISODES.values()])


def expected_column(index):
    return np.array([row[index] for row in HAND_EPISODES.values()], np.float64)


@pytest.mark.parametrize("key, index", [("sr", 1), ("spl", 2), ("pr", 3), ("ppl", 4),
                                        ("reference_ppl", 5)])
def test_hand_computed_episode_metrics(hand_batch, key, index):
    np.testing.assert_allclose(episode_metrics(hand_batch)[key], expected_column(index), atol=1e-12)


def test_padding_legs_are_ignored(hand_batch):
    # the batch pads legs to 4 columns; l per episode: 4, 3, 2, 0, 6, 7, 10, ∞
    shortest = episode_metrics(hand_batch)["shortest_path"]
    np.testing.assert_array_equal(shortest, [4, 3, 2, 0, 6, 7, 10, math.inf])
    assert hand_batch.leg_lengths.shape == (8, 4)


def reference_scores(record):
    """Plain-Python per-episode formulas, one episode at a time."""
    def weighted(weight, shortest, path):
        denominator = max(path, shortest)
        ratio = shortest / denominator if denominator > 0 else 0.0
        return weight * (0.0 if math.isnan(ratio) else ratio)

    pr = record.goals_reached / record.num_goals
    success = float(record.goals_reached == record.num_goals)
    total = sum(record.leg_lengths)
    return dict(sr=success, spl=weighted(success, total, record.path_length), pr=pr,
                ppl=weighted(pr, total, record.path_length),
                reference_ppl=weighted(pr, record.leg_lengths[0], record.path_length))


@pytest.fixture(scope="module")
def random_records():
    rng = np.random.default_rng(7)
    records = []
    for _ in range(60):
        k = int(rng.integers(1, 5))
        records.append(rec(k, int(rng.integers(0, k + 1)), float(rng.uniform(0, 30)),
                           rng.uniform(0.5, 9, size=k), steps=int(rng.integers(1, 501))))
    return records


def test_vectorised_metrics_match_per_episode_reference(random_records):
    got = episode_metrics(batch_from_records(random_records))
    for key in ("sr", "spl", "pr", "ppl", "reference_ppl"):
        want = [reference_scores(r)[key] for r in random_records]
        np.testing.assert_allclose(got[key], want, rtol=1e-12, err_msg=key)


def test_one_goal_scores_coincide(random_records):
    ones = [r for r in random_records if r.num_goals == 1]
    got = episode_metrics(batch_from_records(ones))
    np.testing.assert_array_equal(got["sr"], got["pr"])
    np.testing.assert_allclose(got["spl"], got["ppl"])
    np.testing.assert_allclose(got["spl"], got["reference_ppl"])


def test_jitted_metrics_match_numpy(hand_batch):
    device_batch = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32 if x.dtype.kind == "f"
                                                      else jnp.int32), hand_batch)
    jitted = jax.jit(episode_metrics)(device_batch)
    host = episode_metrics(hand_batch)
    assert isinstance(jitted["ppl"], jax.Array)
    for key in ("sr", "spl", "pr", "ppl", "reference_ppl"):
        np.testing.assert_allclose(np.asarray(jitted[key]), host[key], atol=1e-6, err_msg=key)


def test_records_from_a_device_batch_round_trip(hand_batch):
    device = jax.tree.map(jnp.asarray, hand_batch)
    records = records_from_batch(device, dataset="t")
    assert records[0] == rec(1, 1, 5.0, [4.0], steps=30, dataset="t")
    np.testing.assert_allclose(episode_metrics(batch_from_records(records))["spl"],
                               expected_column(2), atol=1e-6)


# Three envs, four steps, success radius 1 m.  Distances to the current goal where each action
# was chosen, P(STOP), whether STOP was chosen; env 2's last step is not valid (its episode ended).
#            t=0            t=1            t=2            t=3
STOP_DISTANCE = [[2.5, 1.5, 0.4], [1.2, 0.9, 0.4], [0.7, 0.6, 3.0], [0.3, 1.4, 9.0]]
STOP_PROB = [[0.1, 0.2, 0.6], [0.2, 0.5, 0.7], [0.4, 0.1, 0.3], [0.8, 0.6, 0.9]]
STOP_CHOSEN = [[False, False, False], [False, False, True], [False, False, True], [True, True, True]]
STOP_VALID = [[True] * 3, [True] * 3, [True] * 3, [True, True, False]]


@pytest.mark.parametrize("backend", [np.asarray, jnp.asarray])
def test_stop_diagnostics_by_hand(backend):
    arrays = [backend(np.array(a, dtype)) for a, dtype in ((STOP_PROB, np.float32), (STOP_CHOSEN, bool),
                                                            (STOP_DISTANCE, np.float32), (STOP_VALID, bool))]
    out = jax.jit(stop_diagnostics, static_argnums=3)(*arrays[:3], 1.0, arrays[3]) if backend is jnp.asarray \
        else stop_diagnostics(*arrays[:3], 1.0, arrays[3])
    # valid STOP calls: env 0 t3 at 0.3 m (hit), env 1 t3 at 1.4 m (miss), env 2 t1 at 0.4 m (hit),
    # env 2 t2 at 3.0 m (miss); env 2 t3 is not valid → precision 2 / 4
    assert float(out["stop/calls"]) == 4 and float(out["stop/precision"]) == pytest.approx(0.5)
    # all three envs came within 1 m (0.7; 0.9 and 0.6; 0.4); env 1 never chose STOP there → 2 / 3
    assert float(out["stop/near"]) == 3 and float(out["stop/recall"]) == pytest.approx(2 / 3)
    # buckets of the 11 valid steps: < 0.5: 0.4, 0.4, 0.3 (P 0.6, 0.7, 0.8; STOP at the last two)
    assert float(out["stop/steps_lt_0.5m"]) == 3
    assert float(out["stop/p_stop_lt_0.5m"]) == pytest.approx(0.7)
    assert float(out["stop/freq_lt_0.5m"]) == pytest.approx(2 / 3)
    # 0.5–1: 0.9, 0.7, 0.6 (P 0.5, 0.4, 0.1; no STOP); 1–2: 1.5, 1.2, 1.4 (P 0.2, 0.2, 0.6; one STOP)
    assert float(out["stop/p_stop_0.5_1m"]) == pytest.approx(1 / 3)
    assert float(out["stop/freq_0.5_1m"]) == 0.0
    assert float(out["stop/p_stop_1_2m"]) == pytest.approx(1 / 3)
    assert float(out["stop/freq_1_2m"]) == pytest.approx(1 / 3)
    # ≥ 2: 2.5, 3.0 (P 0.1, 0.3; STOP at 3.0); 9.0 is not valid
    assert float(out["stop/steps_gt_2m"]) == 2 and float(out["stop/p_stop_gt_2m"]) == pytest.approx(0.2)
    assert float(out["stop/freq_gt_2m"]) == pytest.approx(0.5)
    # stop distances 0.3, 0.4, 1.4, 3.0: mean 1.275; linear percentiles at ranks 0.15, 1.5, 2.85:
    # 0.3 + 0.15 · 0.1 = 0.315, (0.4 + 1.4) / 2 = 0.9, 1.4 + 0.85 · 1.6 = 2.76
    assert float(out["stop/stops"]) == 4 and float(out["stop/distance_mean"]) == pytest.approx(1.275)
    for key, value in (("p5", 0.315), ("p50", 0.9), ("p95", 2.76)):
        assert float(out[f"stop/distance_{key}"]) == pytest.approx(value, abs=1e-6), key
    assert all(float(out[f"stop/closeness_{b}"]) == 0.0 for b in DISTANCE_BUCKETS), "no estimate given"


def test_stop_diagnostics_average_the_head_estimate_by_bucket():
    distance = np.array(STOP_DISTANCE, np.float32)
    closeness = np.maximum(1.0 - distance / 2.0, 0.0)  # a perfect head: the label itself
    out = stop_diagnostics(np.array(STOP_PROB), np.array(STOP_CHOSEN), distance, 1.0, np.array(STOP_VALID),
                           closeness)
    # valid steps per bucket (see the hand case above): < 0.5: 0.4, 0.4, 0.3; 0.5–1: 0.9, 0.7, 0.6;
    # 1–2: 1.5, 1.2, 1.4; ≥ 2: 2.5, 3.0 (label 0)
    for bucket, metres in (("lt_0.5m", (0.4, 0.4, 0.3)), ("0.5_1m", (0.9, 0.7, 0.6)), ("1_2m", (1.5, 1.2, 1.4)),
                           ("gt_2m", (2.5, 3.0))):
        expected = np.mean([max(1 - m / 2, 0) for m in metres])
        assert float(out[f"stop/closeness_{bucket}"]) == pytest.approx(expected, abs=1e-6), bucket


def test_stop_diagnostics_without_any_stop_stay_finite():
    out = stop_diagnostics(np.full((2, 1), 0.3), np.zeros((2, 1), bool), np.array([[3.0], [2.5]]), 1.0,
                           np.ones((2, 1), bool))
    assert float(out["stop/calls"]) == 0 and float(out["stop/precision"]) == 0.0
    assert float(out["stop/near"]) == 0 and float(out["stop/recall"]) == 0.0
    assert float(out["stop/stops"]) == 0 and float(out["stop/distance_p50"]) == 0.0
    assert float(out["stop/p_stop_gt_2m"]) == pytest.approx(0.3)
    with pytest.raises(ValueError, match=r"\(T, B\) arrays of one shape"):
        stop_diagnostics(np.zeros((2, 1)), np.zeros((2, 2), bool), np.zeros((2, 1)), 1.0, np.ones((2, 1), bool))
    with pytest.raises(ValueError, match="closeness"):
        stop_diagnostics(np.zeros((2, 1)), np.zeros((2, 1), bool), np.zeros((2, 1)), 1.0, np.ones((2, 1), bool),
                         np.zeros((1, 2)))


def test_stop_markdown_table():
    row = {k: float(v) for k, v in stop_diagnostics(*(np.array(a) for a in (STOP_PROB, STOP_CHOSEN, STOP_DISTANCE)),
                                                      1.0, np.array(STOP_VALID)).items()}
    row["stop/recall"] = None  # a ratio without data
    lines = stop_markdown_table({"hand": row}).splitlines()
    assert lines[0].startswith("| Dataset | STOP precision | STOP recall | P(STOP) < 0.5 / 0.5–1 / 1–2 / > 2 m |")
    # the hand case above: precision 0.5; P(STOP) 0.7, 1/3, 1/3, 0.2; chosen 2/3, 0, 1/3, 0.5
    assert lines[2] == ("| hand | 0.50 | – | 0.70 / 0.33 / 0.33 / 0.20 | 0.67 / 0.00 / 0.33 / 0.50 "
                        "| 1.27 (0.32 / 0.90 / 2.76) | 0.00 / 0.00 / 0.00 / 0.00 |")
    older = {k: v for k, v in row.items() if "closeness" not in k}  # a summary written before the column
    assert stop_markdown_table({"old": older}).splitlines()[2].endswith("| – / – / – / – |")
    with pytest.raises(ValueError, match="stop_summary"):
        stop_markdown_table({"x": {"stop/precision": 1.0}})


def test_per_action_accuracy_by_hand():
    # labels and argmaxes over 5 steps (the last invalid): STOP 2 of 2, forward 1 of 2, left 0 of 1
    labels = np.array([[0, 0, 1], [1, 2, 3]])
    argmax = np.array([[0, 0, 1], [3, 1, 0]])
    valid = np.array([[True, True, True], [True, True, False]])
    logits = np.eye(4)[argmax] * 5.0
    for backend in (np.asarray, jnp.asarray):
        out = per_action_accuracy(backend(logits), backend(labels), backend(valid))
        assert {k: float(v) for k, v in out.items()} == pytest.approx(
            {"acc/stop": 1.0, "acc/forward": 0.5, "acc/left": 0.0, "acc/right": 0.0})
    with pytest.raises(ValueError, match="logits"):
        per_action_accuracy(np.zeros((2, 3, 5)), labels, valid)


def test_change_accuracy_by_hand():
    # one env over 5 steps: fed (executed) actions 1 2 2 2 0, labels 1 2 2 3 0, episode start at step 3.
    # Counted: steps 1, 2, 4 (step 0 has no fed previous action, step 3 starts an episode).
    # Changed (label at t != action fed from t − 1): step 1 (2 vs 1), step 4 (0 vs 2); step 2 (2 vs 2) is
    # a copy.  Argmax 2 at step 1 (right), 3 at step 4 (wrong): accuracy 1 of 2, share 2 of 3.
    fed = np.array([[1], [2], [2], [2], [0]])
    labels = np.array([[1], [2], [2], [3], [0]])
    starts = np.array([[True], [False], [False], [True], [False]])
    argmax = np.array([[1], [2], [0], [3], [3]])
    logits = np.eye(4)[argmax] * 5.0
    for backend in (np.asarray, jnp.asarray):
        out = change_accuracy(backend(logits), backend(labels), backend(fed), backend(starts))
        assert {k: float(v) for k, v in out.items()} == pytest.approx({"acc/change": 0.5, "change_share": 2 / 3})
    with pytest.raises(ValueError, match="fed_actions"):
        change_accuracy(logits, labels, fed[:3], starts)


def test_summarise_normal_interval_by_hand():
    records = [HAND_EPISODES[n][0] for n in ("1g_success", "1g_failure", "1g_short_walk",
                                             "1g_zero_zero")]
    summary = summarise(records)
    assert summary["episodes"] == 4
    # SR values 1, 0, 1, 1: mean 0.75, sample std = sqrt((3·0.0625 + 0.5625) / 3) = 0.5,
    # half-width = 1.96 · 0.5 / √4 = 0.49
    assert summary["sr"] == pytest.approx(0.75)
    assert summary["sr"] - summary["sr_lo"] == pytest.approx(Z95 * 0.25, rel=1e-6)
    assert summary["sr_hi"] == 1.0  # 0.75 + 0.49, clipped to the rate's range
    # SPL values 0.8, 0, 1, 0: mean 0.45; deviations .35, -.45, .55, -.45, squares sum 0.83,
    # std = sqrt(0.83 / 3) = 0.525991, half = 1.96 · 0.525991 / 2 = 0.515467
    assert summary["spl"] == pytest.approx(0.45)
    assert summary["spl_hi"] - summary["spl"] == pytest.approx(Z95 * math.sqrt(0.83 / 3) / 2)
    # steps 30, 500, 6, 1: mean 134.25
    assert summary["steps"] == pytest.approx(134.25)


def test_single_episode_has_no_normal_interval():
    mean, low, high = mean_interval([0.7])
    assert mean == 0.7 and math.isnan(low) and math.isnan(high)


def test_normal_interval_of_a_rate_near_zero_stays_inside_its_range():
    values = np.zeros(1000)
    values[:2] = 1.0  # 0.2 % success: mean − 1.96·σ/√n is negative
    mean, low, high = mean_interval(values)
    assert low < 0 < mean < high
    assert mean_interval(values, bounds=(0.0, 1.0)) == (mean, 0.0, high)
    assert mean_interval(1 - values, bounds=(0.0, 1.0))[2] == 1.0


def test_bootstrap_is_seeded_and_close_to_normal_for_large_samples():
    values = (np.random.default_rng(3).uniform(size=2000) < 0.6).astype(float)
    cfg = SummaryConfig(ci_method="bootstrap", bootstrap_samples=2000, seed=1)
    mean, low, high = mean_interval(values, cfg)
    assert (low, high) == mean_interval(values, cfg)[1:]
    assert (low, high) != mean_interval(values, SummaryConfig("bootstrap", 0.95, 2000, seed=2))[1:]
    _, normal_low, normal_high = mean_interval(values)
    assert low < mean < high
    assert (high - low) == pytest.approx(normal_high - normal_low, rel=0.1)
    assert mean_interval(np.full(5, 0.3), cfg)[1:] == pytest.approx((0.3, 0.3))


def test_summarise_by_dataset_and_markdown_table():
    records = [rec(1, 1, 5.0, [4.0], dataset="1-goal hard"),
               rec(1, 0, 2.0, [3.0], dataset="1-goal hard"),
               rec(2, 1, 8.0, [2.0, 2.0], dataset="2-goal")]
    rows = summarise_by_dataset(records)
    assert list(rows) == ["1-goal hard", "2-goal"]
    # 1-goal hard: SR 1, 0 → 50.0 ± 1.96 · 0.7071 / √2 · 100 = 98.0 and SPL 0.8, 0 → 40.0 ± 78.4,
    # both clipped to [0, 100]: a symmetric clip still reads ±, an asymmetric one as a range
    # 2-goal (one episode, no interval): PR 1/2 = 50.0; PPL 1/2 · 4 / 8 = 25.0
    assert markdown_table(rows) == "\n".join([
        "| Dataset | Episodes | SR / PR | SPL / PPL |",
        "|---|---|---|---|",
        "| 1-goal hard | 2 | 50.0 ± 50.0 | 40.0 [0.0, 100.0] |",
        "| 2-goal | 1 | 50.0 | 25.0 |",
    ])
    # reference PPL of the 2-goal row: 1/2 · 2 / max(8, 2) = 0.125; steps are not scaled
    table = markdown_table({"2-goal": rows["2-goal"]}, columns=[("ref PPL", "reference_ppl"),
                                                                ("Steps", "steps")], digits=2)
    assert table.splitlines()[-1] == "| 2-goal | 1 | 12.50 | 0.00 |"
    with pytest.raises(ValueError, match="rows must come from summarise"):
        markdown_table({"x": {"episodes": 1}})


@pytest.mark.parametrize("kwargs, message", [
    (dict(num_goals=0, goals_reached=0, path_length=1.0, leg_lengths=()), "num_goals"),
    (dict(num_goals=2, goals_reached=3, path_length=1.0, leg_lengths=(1, 1)), "goals_reached"),
    (dict(num_goals=2, goals_reached=1, path_length=1.0, leg_lengths=(1,)), "one geodesic"),
    (dict(num_goals=1, goals_reached=1, path_length=1.0, leg_lengths=(-1,)), "non-negative"),
    (dict(num_goals=1, goals_reached=1, path_length=math.nan, leg_lengths=(1,)), "path_length"),
    (dict(num_goals=1, goals_reached=1, path_length=1.0, leg_lengths=(1,), steps=-1), "steps"),
    (dict(num_goals=2, goals_reached=1, path_length=1.0, leg_lengths=(1, 1), success=True),
     "contradicts"),
])
def test_invalid_records_are_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        EpisodeRecord(**kwargs)


def test_success_flag_is_derived_and_bad_inputs_rejected():
    assert rec(2, 2, 1.0, [1, 1]).success is True and rec(2, 1, 1.0, [1, 1]).success is False
    with pytest.raises(ValueError, match="no episode records"):
        summarise([])
    with pytest.raises(ValueError, match="ci_method"):
        SummaryConfig(ci_method="exact")
