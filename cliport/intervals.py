"""How uncertain a score is: 95 % intervals over evaluated episodes, pooled across seeds.

A table cell is the mean of per-episode scores (0-100). Where every score is 0 or 100 (success or
failure), the interval is the Wilson score interval of the success proportion; where the task
gives partial credit, it is a bootstrap interval of the mean (BCa, 10,000 resamples drawn from a
generator seeded by ``seed``, so the same episodes always give the same interval). With three or
more seeds the spread of the per-seed means is reported as well.

    >>> iv = score_interval([100.0] * 9 + [0.0])
    >>> iv.method, round(iv.mean, 1), round(iv.low, 1), round(iv.high, 1)
    ('wilson', 90.0, 59.6, 98.2)
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

__all__ = ["ScoreInterval", "score_interval", "pooled_interval", "mean_interval", "CONFIDENCE", "BOOTSTRAP_RESAMPLES"]

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 10_000


@dataclass(frozen=True)
class ScoreInterval:
    mean: float  # mean episode score, 0-100
    low: float  # the interval's bounds, 0-100
    high: float
    episodes: int  # episodes pooled into the interval
    method: str  # "wilson" (0/1 scores) or "bootstrap" (partial credit)
    seeds: int = 1
    seed_std: float | None = None  # standard deviation of the per-seed means (3 or more seeds)

    def as_dict(self) -> dict:
        return asdict(self)

    def contains(self, value: float) -> bool:
        return self.low - 1e-9 <= value <= self.high + 1e-9


def _is_binary(scores: np.ndarray) -> bool:
    return bool(np.all(np.isclose(scores, 0.0) | np.isclose(scores, 100.0)))


def score_interval(scores: Sequence[float], confidence: float = CONFIDENCE, seed: int = 0) -> ScoreInterval:
    """The mean of ``scores`` (each 0-100) with its ``confidence`` interval (see the module doc)."""
    from scipy import stats

    x = np.asarray(scores, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"score_interval: expected a non-empty list of episode scores, got shape {x.shape}")
    if np.any(x < -1e-6) | np.any(x > 100 + 1e-6):
        raise ValueError(f"score_interval: episode scores must lie in [0, 100], got {x.min()} .. {x.max()}")
    mean = float(x.mean())
    if _is_binary(x):
        k = int(np.isclose(x, 100.0).sum())
        ci = stats.binomtest(k, x.size).proportion_ci(confidence_level=confidence, method="wilson")
        return ScoreInterval(mean, 100.0 * float(ci.low), 100.0 * float(ci.high), int(x.size), "wilson")
    if x.size < 2:  # one partial-credit episode says nothing about the spread
        return ScoreInterval(mean, 0.0, 100.0, 1, "bootstrap")
    low, high = mean_interval(x, confidence, seed)
    return ScoreInterval(mean, max(0.0, low), min(100.0, high), int(x.size), "bootstrap")


def mean_interval(values: Sequence[float], confidence: float = CONFIDENCE, seed: int = 0) -> tuple[float, float]:
    """The ``confidence`` bootstrap interval (BCa, percentile where BCa degenerates) of the mean
    of any measured values (two or more), drawn from a generator seeded by ``seed``."""
    from scipy import stats

    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or x.size < 2:
        raise ValueError(f"mean_interval: expected two or more values, got shape {x.shape}")
    if np.allclose(x, x[0]):
        return float(x.mean()), float(x.mean())
    res = stats.bootstrap((x,), np.mean, confidence_level=confidence, n_resamples=BOOTSTRAP_RESAMPLES,
                          method="BCa", rng=np.random.default_rng(seed))
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (np.isfinite(low) and np.isfinite(high)):  # BCa can degenerate on very skewed samples
        res = stats.bootstrap((x,), np.mean, confidence_level=confidence, n_resamples=BOOTSTRAP_RESAMPLES,
                              method="percentile", rng=np.random.default_rng(seed))
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return low, high


def pooled_interval(per_seed: Sequence[Sequence[float]], confidence: float = CONFIDENCE,
                    seed: int = 0) -> ScoreInterval:
    """One cell over several training seeds: the interval of all their episodes pooled, and the
    spread (standard deviation) of the per-seed means when there are three or more seeds."""
    groups = [list(s) for s in per_seed if len(s)]
    if not groups:
        raise ValueError("pooled_interval: no episodes")
    iv = score_interval([v for g in groups for v in g], confidence, seed)
    spread = float(np.std([np.mean(g) for g in groups])) if len(groups) >= 3 else None
    return ScoreInterval(iv.mean, iv.low, iv.high, iv.episodes, iv.method, len(groups), spread)
