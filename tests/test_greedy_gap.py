"""bench/greedy_gap.py's figures on hand-made trajectories: a tip that lands in the ball
succeeds; one that jumps over it between two control steps fails and is counted as passing
within the radius; one that stops short is not."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("greedy_gap", ROOT / "bench" / "greedy_gap.py")
greedy_gap = importlib.util.module_from_spec(spec)
spec.loader.exec_module(greedy_gap)


def test_a_tip_that_jumps_over_the_ball_is_counted_as_passing_through():
    radius = 0.025
    # x positions (m) at the reset and after 3 steps; the ball at x = 0.
    xs = np.array(
        [
            [-0.10, -0.10, -0.10],
            [-0.05, -0.045, -0.08],
            [0.00, 0.04, -0.06],  # episode 0 lands in the ball; episode 1 jumps over it
            [0.00, 0.10, -0.045],  # episode 2 stops 4.5 cm short
        ]
    )
    tip = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], axis=-1)
    ball = np.zeros_like(tip)
    live = np.ones(xs.shape, bool)
    live[0] = False  # the reset's row
    live[3, 0] = False  # episode 0 ended on its success
    f = greedy_gap.gap_figures(tip, ball, live, radius)
    assert f["success"] == 1 / 3 and f["failures"] == 2
    assert f["went_through"] == 0.5  # episode 1, not episode 2
    np.testing.assert_allclose(f["closest_median_m"], (0.04 + 0.045) / 2)
    assert f["closest_under_2r"] == 1.0
    # Episode 1's closest step (x = 0.04) came after a step of 8.5 cm, episode 2's after 1.5 cm.
    np.testing.assert_allclose(f["speed_at_closest_median"], (0.085 + 0.015) / 2)
