"""How an evaluated agent spends its steps: the share of each action, the forward steps that did
not move it (into a wall or a box), the turns that undo the turn before them (dithering), and how
its episodes ended (STOP, the step limit, stuck).

`tally_actions` adds one step of E episodes inside the evaluation's scan; `action_summary` and
`end_reasons` turn the per-episode sums into the evaluation JSON's numbers;
`segment_action_metrics` gives the same shares of a DAgger or PPO segment for the training log.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

from memonav_jax.env.navenv import FORWARD, LEFT, RIGHT, STOP

ACTION_NAMES = {STOP: "stop", FORWARD: "forward", LEFT: "left", RIGHT: "right"}
BLOCKED_SHARE = 0.5  # a forward step that moves the agent less than this share of forward_m is blocked
END_REASONS = ("stop", "step_limit", "stuck")


@struct.dataclass
class ActionTally:
    """Per-episode action sums over the steps of a running episode (leading axis E).

    counts: (E, 4) int32, steps per action (column = action id, names in `ACTION_NAMES`).
    blocked: (E,) int32, FORWARD steps that moved the agent less than `BLOCKED_SHARE` × forward_m.
    reversals: (E,) int32, LEFT steps right after a RIGHT and RIGHT steps right after a LEFT.
    """

    counts: jnp.ndarray
    blocked: jnp.ndarray
    reversals: jnp.ndarray


def empty_action_tally(num_episodes: int) -> ActionTally:
    """Zero sums for `num_episodes` episodes (a scan carry)."""
    zeros = jnp.zeros(num_episodes, jnp.int32)
    return ActionTally(jnp.zeros((num_episodes, len(ACTION_NAMES)), jnp.int32), zeros, zeros)


def is_reversal(previous, action):
    """Where `action` turns back the turn `previous` made (LEFT after RIGHT, RIGHT after LEFT)."""
    return ((action == LEFT) & (previous == RIGHT)) | ((action == RIGHT) & (previous == LEFT))


def tally_actions(tally: ActionTally, action, previous, position, next_position, forward_m: float,
                  valid) -> ActionTally:
    """Adds one step: action (E,) int, the episode's previous action (E,) int (policy.NO_ACTION at
    its start), the agent's (E, 2) position before and after the step (metres), the nominal
    forward step `forward_m`, and (E,) bool `valid` (running episodes)."""
    chosen = (action[:, None] == jnp.arange(len(ACTION_NAMES))) & valid[:, None]
    moved = jnp.linalg.norm(next_position - position, axis=-1)
    blocked = (action == FORWARD) & (moved < BLOCKED_SHARE * forward_m) & valid
    return ActionTally(tally.counts + chosen, tally.blocked + blocked,
                       tally.reversals + (is_reversal(previous, action) & valid))


def segment_action_metrics(action, pose, done, forward_m: float) -> dict:
    """The shares of a training segment (T, B): actions/<name>_share over every step, and
    actions/blocked_forward_share over the FORWARD steps whose next pose is in the segment (not the
    last step, nor one that ends its episode), and actions/turn_reversal_share over the turns
    whose previous step is in the segment and in the same episode.  action (T, B) int, pose (T, B, 3), done (T, B) bool
    (the step ended its episode).  Jittable; 0 where a share has no steps."""
    chosen = action[..., None] == jnp.arange(len(ACTION_NAMES))
    out = {f"actions/{name}_share": chosen[..., index].mean() for index, name in ACTION_NAMES.items()}
    moved = jnp.linalg.norm(pose[1:, :, :2] - pose[:-1, :, :2], axis=-1)
    forward = (action[:-1] == FORWARD) & ~done[:-1]
    blocked = forward & (moved < BLOCKED_SHARE * forward_m)
    out["actions/blocked_forward_share"] = blocked.sum() / jnp.maximum(forward.sum(), 1)
    turns = ((action[1:] == LEFT) | (action[1:] == RIGHT)) & ~done[:-1]
    reversals = is_reversal(action[:-1], action[1:]) & ~done[:-1]
    out["actions/turn_reversal_share"] = reversals.sum() / jnp.maximum(turns.sum(), 1)
    return out


def end_reasons(ended_by_stop, steps, max_steps: int) -> np.ndarray:
    """(E,) str, how each episode ended: "stop" (its last goal's STOP), "step_limit" (`max_steps`
    steps), else "stuck" (no geodesic progress for env.stuck_steps steps).  ended_by_stop (E,) bool,
    steps (E,) int."""
    ended_by_stop, steps = np.asarray(ended_by_stop, bool), np.asarray(steps)
    return np.where(ended_by_stop, "stop", np.where(steps >= max_steps, "step_limit", "stuck"))


def action_summary(counts, blocked, reversals, reasons) -> dict:
    """Scalars over E episodes: actions/<name>_share (share of all steps taking that action),
    actions/blocked_forward_share (share of FORWARD steps that were blocked; None without
    any), actions/turn_reversal_share (share of LEFT / RIGHT steps that undo the turn before
    them; None without turns), and end/<reason> (episodes ended that way, `END_REASONS`).
    counts (E, 4), blocked (E,), reversals (E,), reasons (E,) str from `end_reasons`."""
    counts, blocked, reasons = np.asarray(counts), np.asarray(blocked), np.asarray(reasons)
    totals = counts.sum(axis=0)
    steps = max(int(totals.sum()), 1)
    out = {f"actions/{name}_share": float(totals[index]) / steps for index, name in ACTION_NAMES.items()}
    forwards = int(totals[FORWARD])
    out["actions/blocked_forward_share"] = float(blocked.sum()) / forwards if forwards else None
    turns = int(totals[LEFT] + totals[RIGHT])
    out["actions/turn_reversal_share"] = float(np.sum(reversals)) / turns if turns else None
    out.update({f"end/{reason}": int(np.sum(reasons == reason)) for reason in END_REASONS})
    return out


def behaviour_markdown_table(rows: dict, digits: int = 2) -> str:
    """A Markdown table: one row per dataset (name → dict with the `action_summary` keys)."""
    names = [ACTION_NAMES[i] for i in sorted(ACTION_NAMES)]
    header = ["Dataset", "share of steps " + " / ".join(n if n != "stop" else "STOP" for n in names),
              "forwards blocked", "turns reversed", "ended by STOP / step limit / stuck"]
    number = lambda value: "–" if value is None else f"{float(value):.{digits}f}"
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, summary in rows.items():
        shares = " / ".join(number(summary[f"actions/{n}_share"]) for n in names)
        ends = " / ".join(str(summary[f"end/{reason}"]) for reason in END_REASONS)
        blocked, reversed_ = (number(summary[f"actions/{k}"]) for k in ("blocked_forward_share", "turn_reversal_share"))
        lines.append(f"| {name} | {shares} | {blocked} | {reversed_} | {ends} |")
    return "\n".join(lines)
