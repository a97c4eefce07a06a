"""tests.integration.direction_probe: its scores by hand, and a short run that logs them."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from tests.integration import direction_probe


def test_held_out_scores_of_exact_opposite_and_mirrored_predictions():
    offset = jnp.array([0.3, -1.2, 2.8, -0.1])
    exact = jnp.stack([jnp.cos(offset), jnp.sin(offset)], axis=-1)
    scores = {k: float(v) for k, v in direction_probe.held_out_scores(exact, offset).items()}
    assert scores == pytest.approx({"held_loss": 0.0, "held_within_45deg": 1.0, "held_side": 1.0}, abs=1e-6)
    opposite = {k: float(v) for k, v in direction_probe.held_out_scores(-exact, offset).items()}
    assert opposite == pytest.approx({"held_loss": 4.0, "held_within_45deg": 0.0, "held_side": 0.0}, abs=1e-5)
    mirrored = exact * jnp.array([1.0, -1.0])  # the right distance ahead, the wrong side
    assert float(direction_probe.held_out_scores(mirrored, offset)["held_side"]) == 0.0


@pytest.mark.slow
def test_a_short_probe_run_logs_its_scores(capsys):
    assert direction_probe.main(["--steps", "2", "--batch", "4", "--every", "1", "agent.vis_base_width=4"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    for r in rows:
        assert np.isfinite(r["train_loss"]) and 0.0 <= r["held_loss"] <= 4.0
        assert 0.0 <= r["held_within_45deg"] <= 1.0 and r["vis_base_width"] == 4 and r["panorama"] == [8, 32]
