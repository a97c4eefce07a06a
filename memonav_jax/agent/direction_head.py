"""The direction head: [e_cur, e_goal] -> (cos, sin) of the shortest path's direction.

F_vis's direction pretraining (`train.direction`) fits it at random reachable poses; with
`agent.direction_input` the policy keeps it, frozen, and reads its output (beyond the paper).
"""

from __future__ import annotations

import flax.linen as nn


class DirectionHead(nn.Module):
    """[e_cur, e_goal] (B, 2D) -> (B, outputs) through two ReLU layers of `width`: (cos, sin) of the
    path's direction, and with outputs 3 the logit of "the goal is within the success radius"."""

    width: int
    outputs: int = 2

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.relu(nn.Dense(self.width)(x))
        return nn.Dense(self.outputs)(x)
