"""Benchmark statistics (host side, numpy): bootstrap intervals and paired comparisons.

Scores are per ego-test values in [0, 1]. The interval of a mean is the 95 % percentile
bootstrap over tests (tests resampled with replacement, `resamples` times, a fixed seed so a
report is reproducible). A comparison of two planners is paired: the difference of their
scores on each test, whose mean gets the same bootstrap interval; an interval that contains 0
is a tie.
"""
from __future__ import annotations

import dataclasses

import numpy as np

RESAMPLES = 2000
LEVEL = 0.95
SEED = 0


@dataclasses.dataclass(frozen=True)
class Interval:
    """Mean of n values with its bootstrap interval [low, high] (same units as the values)."""

    mean: float
    low: float
    high: float
    n: int

    def contains(self, value: float) -> bool:
        return self.low <= value <= self.high

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def text(self, digits: int = 3) -> str:
        """'0.912 [0.890, 0.931]'."""
        return f"{self.mean:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def bootstrap_mean(values, *, resamples: int = RESAMPLES, level: float = LEVEL,
                   seed: int = SEED) -> Interval:
    """Mean of `values` (n,) with its percentile-bootstrap interval at `level`.

    The resampling indices depend only on (n, resamples, seed), so two planners evaluated on
    the same tests are resampled alike. n = 0 gives NaNs; n = 1 a zero-width interval.
    Raises ValueError for values that are not one-dimensional or not finite.
    """
    x = np.asarray(values, np.float64)
    if x.ndim != 1:
        raise ValueError(f"bootstrap_mean: expected a 1-D array of per-test values, got "
                         f"shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("bootstrap_mean: values must be finite (a test without a score "
                         "must be left out, not passed as NaN)")
    if x.size == 0:
        return Interval(float("nan"), float("nan"), float("nan"), 0)
    rows = np.random.default_rng(seed).integers(0, x.size, size=(resamples, x.size))
    means = x[rows].mean(axis=1)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return Interval(float(x.mean()), float(low), float(high), int(x.size))


@dataclasses.dataclass(frozen=True)
class Comparison:
    """Paired difference `first - second` over the tests both planners ran."""

    first: str
    second: str
    difference: Interval

    @property
    def verdict(self) -> str:
        """'first better', 'second better' or 'tie' (the interval contains 0)."""
        if self.difference.contains(0.0):
            return "tie"
        return f"{self.first} better" if self.difference.mean > 0 else f"{self.second} better"

    def as_dict(self) -> dict:
        return {"first": self.first, "second": self.second, "verdict": self.verdict,
                **{f"difference_{k}": v for k, v in self.difference.as_dict().items()}}


def paired_comparison(first: str, first_scores: dict, second: str, second_scores: dict,
                      **bootstrap) -> Comparison:
    """Compare two planners on the tests they share.

    first_scores, second_scores: {test id: score}; tests present in only one are ignored.
    """
    shared = sorted(set(first_scores) & set(second_scores))
    diff = np.array([first_scores[t] - second_scores[t] for t in shared], np.float64)
    return Comparison(first, second, bootstrap_mean(diff, **bootstrap))


def all_comparisons(scores: dict[str, dict], **bootstrap) -> list[Comparison]:
    """Every ordered pair (i < j, in the dict's planner order) of {planner: {test: score}}."""
    names = list(scores)
    return [paired_comparison(a, scores[a], b, scores[b], **bootstrap)
            for i, a in enumerate(names) for b in names[i + 1:]]


def grouped_means(scores: dict, groups: dict, **bootstrap) -> dict[str, Interval]:
    """{group: Interval} of the scores {test: score} of each group {test: group name}."""
    members: dict[str, list[float]] = {}
    for test, value in scores.items():
        members.setdefault(groups.get(test, "unknown"), []).append(value)
    return {g: bootstrap_mean(v, **bootstrap) for g, v in sorted(members.items())}
