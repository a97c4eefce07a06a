"""evaluate/behaviour.py by hand: action counts, blocked forwards, how episodes end."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from memonav_jax.agent.policy import NO_ACTION
from memonav_jax.env.navenv import FORWARD, LEFT, RIGHT, STOP
from memonav_jax.evaluate import behaviour


def test_a_forward_step_that_barely_moves_is_blocked_and_only_running_steps_count():
    tally = behaviour.empty_action_tally(4)
    action = jnp.array([FORWARD, FORWARD, LEFT, FORWARD])
    before = jnp.zeros((4, 2))
    after = jnp.array([[0.05, 0.0], [0.0, 0.24], [0.0, 0.0], [0.0, 0.0]])
    valid = jnp.array([True, True, True, False])
    none = jnp.full(4, NO_ACTION)
    tally = behaviour.tally_actions(tally, action, none, before, after, 0.25, valid)
    tally = behaviour.tally_actions(tally, jnp.array([STOP, RIGHT, RIGHT, STOP]), action, after, after, 0.25, valid)
    np.testing.assert_array_equal(tally.blocked, [1, 0, 0, 0])  # a turn in place is not a blocked forward
    np.testing.assert_array_equal(tally.counts[:, STOP], [1, 0, 0, 0])
    np.testing.assert_array_equal(tally.counts[:, FORWARD], [1, 1, 0, 0])
    np.testing.assert_array_equal(tally.counts[:, LEFT], [0, 0, 1, 0])
    np.testing.assert_array_equal(tally.counts[:, RIGHT], [0, 1, 1, 0])
    np.testing.assert_array_equal(tally.reversals, [0, 0, 1, 0])  # RIGHT after LEFT; not after FORWARD


def test_end_reasons_and_summary_by_hand():
    reasons = behaviour.end_reasons([True, False, False, True], [40, 500, 230, 500], max_steps=500)
    assert reasons.tolist() == ["stop", "step_limit", "stuck", "stop"]  # a STOP at the last step is a STOP
    counts = np.array([[1, 3, 0, 0], [0, 2, 1, 1], [0, 0, 0, 0], [1, 0, 1, 0]])
    out = behaviour.action_summary(counts, np.array([0, 2, 0, 0]), np.array([0, 1, 0, 1]), reasons)
    assert out["actions/forward_share"] == pytest.approx(5 / 10) and out["actions/stop_share"] == pytest.approx(0.2)
    assert out["actions/left_share"] == pytest.approx(0.2) and out["actions/right_share"] == pytest.approx(0.1)
    assert out["actions/blocked_forward_share"] == pytest.approx(2 / 5)
    assert out["actions/turn_reversal_share"] == pytest.approx(2 / 3)
    assert (out["end/stop"], out["end/step_limit"], out["end/stuck"]) == (2, 1, 1)
    table = behaviour.behaviour_markdown_table({"val": out})
    assert table.splitlines()[-1] == "| val | 0.20 / 0.50 / 0.20 / 0.10 | 0.40 | 0.67 | 2 / 1 / 1 |"


def test_no_forward_step_gives_no_blocked_share():
    out = behaviour.action_summary(np.array([[2, 0, 1, 0]]), np.array([0]), np.array([0]), np.array(["stop"]))
    assert out["actions/blocked_forward_share"] is None
    assert "| x | 0.67 / 0.00 / 0.33 / 0.00 | – | 0.00 | 1 / 0 / 0 |" in behaviour.behaviour_markdown_table({"x": out})


def test_segment_shares_skip_the_step_that_ends_an_episode_and_the_last():
    # one env, 4 steps: forward (moved 0.25), forward into a wall (moved 0), forward that ends the
    # episode (the next pose is the new episode's start), and a last forward without a next pose
    action = jnp.array([[FORWARD], [FORWARD], [FORWARD], [FORWARD]])
    pose = jnp.array([[[0.0, 0.0, 0.0]], [[0.25, 0.0, 0.0]], [[0.25, 0.0, 0.0]], [[5.0, 5.0, 0.0]]])
    done = jnp.array([[False], [False], [True], [False]])
    out = behaviour.segment_action_metrics(action, pose, done, 0.25)
    assert float(out["actions/forward_share"]) == 1.0 and float(out["actions/stop_share"]) == 0.0
    assert float(out["actions/blocked_forward_share"]) == pytest.approx(1 / 2)


def test_segment_reversals_count_turns_that_undo_the_one_before_within_an_episode():
    # one env: LEFT, RIGHT (reversal), RIGHT, LEFT (reversal) ending the episode, RIGHT (new episode: none)
    action = jnp.array([[LEFT], [RIGHT], [RIGHT], [LEFT], [RIGHT]])
    done = jnp.array([[False], [False], [False], [True], [False]])
    out = behaviour.segment_action_metrics(action, jnp.zeros((5, 1, 3)), done, 0.25)
    assert float(out["actions/turn_reversal_share"]) == pytest.approx(2 / 3)  # 3 turns with a predecessor
