"""Score intervals: Wilson for success/failure episodes, a seeded bootstrap for partial credit."""
from __future__ import annotations

import numpy as np
import pytest

from cliport.intervals import pooled_interval, score_interval


def test_wilson_interval_of_success_episodes_matches_the_formula():
    iv = score_interval([100.0] * 9 + [0.0])
    z, n, p = 1.959963984540054, 10, 0.9
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    assert iv.method == "wilson" and iv.episodes == 10 and iv.mean == pytest.approx(90.0)
    assert (iv.low, iv.high) == pytest.approx((100 * (centre - half), 100 * (centre + half)))
    # No success in 50 episodes still leaves room above 0, and all 50 room below 100.
    none, every = score_interval([0.0] * 50), score_interval([100.0] * 50)
    assert none.low == 0.0 and none.high == pytest.approx(7.13, abs=0.01)
    assert every.high == 100.0 and every.low == pytest.approx(92.87, abs=0.01)


def test_ten_episode_cells_cannot_separate_sixty_from_ninety():
    # The wobble seen on 10-episode learning curves: 6/10 and 9/10 have overlapping intervals.
    a, b = score_interval([100.0] * 6 + [0.0] * 4), score_interval([100.0] * 9 + [0.0])
    assert a.high > b.low
    # With 100 episodes each, they separate.
    a, b = score_interval([100.0] * 60 + [0.0] * 40), score_interval([100.0] * 90 + [0.0] * 10)
    assert a.high < b.low


def test_partial_credit_uses_a_seeded_bootstrap_that_covers_the_mean():
    rng = np.random.default_rng(3)
    scores = list(rng.choice([0.0, 100 / 3, 200 / 3, 100.0], size=40))
    iv = score_interval(scores)
    assert iv.method == "bootstrap" and iv.low < iv.mean < iv.high
    assert score_interval(scores) == iv  # the same episodes, the same interval
    assert 0.0 <= iv.low and iv.high <= 100.0
    # Its width is close to the normal approximation's for a sample this size.
    se = np.std(scores, ddof=1) / np.sqrt(len(scores))
    assert iv.high - iv.low == pytest.approx(2 * 1.96 * se, rel=0.2)
    # The interval holds the true mean in about 95 % of repeated samples.
    hits = 0
    for i in range(200):
        sample = np.random.default_rng(100 + i).choice([0.0, 50.0, 100.0], size=30, p=[0.3, 0.3, 0.4])
        hits += score_interval(list(sample), seed=i).contains(55.0)
    assert 0.88 <= hits / 200 <= 0.99


def test_one_partial_credit_episode_spans_the_whole_range():
    iv = score_interval([50.0])
    assert (iv.low, iv.high, iv.method) == (0.0, 100.0, "bootstrap")


def test_seeds_are_pooled_and_their_spread_reported_from_three():
    two = pooled_interval([[100.0, 0.0], [100.0, 100.0]])
    assert two.episodes == 4 and two.seeds == 2 and two.seed_std is None and two.mean == 75.0
    three = pooled_interval([[100.0, 0.0], [100.0, 100.0], [0.0, 0.0]])
    assert three.seeds == 3 and three.seed_std == pytest.approx(np.std([50.0, 100.0, 0.0]))
    assert three.as_dict()["episodes"] == 6


def test_bad_scores_are_refused():
    with pytest.raises(ValueError, match="non-empty"):
        score_interval([])
    with pytest.raises(ValueError, match=r"\[0, 100\]"):
        score_interval([0.5, 150.0])
    with pytest.raises(ValueError, match="no episodes"):
        pooled_interval([[], []])
