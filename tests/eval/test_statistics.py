"""Benchmark statistics: bootstrap intervals cover the mean at their level, paired
comparisons see a small consistent difference that unpaired intervals cannot, ties are ties."""
import numpy as np
import pytest

from dtpp_jax.eval import statistics as st


def test_constant_scores_give_a_zero_width_interval():
    iv = st.bootstrap_mean([0.7] * 12)
    assert (iv.mean, iv.low, iv.high, iv.n) == pytest.approx((0.7, 0.7, 0.7, 12))
    assert iv.text() == "0.700 [0.700, 0.700]"


def test_interval_covers_the_true_mean_at_about_its_level():
    rng = np.random.default_rng(1)
    covered = [st.bootstrap_mean(rng.uniform(0, 1, 40), resamples=500, seed=k).contains(0.5)
               for k in range(300)]
    assert 0.90 <= np.mean(covered) <= 0.98, np.mean(covered)


def test_interval_narrows_with_more_tests():
    rng = np.random.default_rng(2)
    small = st.bootstrap_mean(rng.uniform(0, 1, 25))
    large = st.bootstrap_mean(rng.uniform(0, 1, 400))
    ratio = (small.high - small.low) / (large.high - large.low)
    assert 2.5 < ratio < 6.0, ratio  # ~ sqrt(400 / 25) = 4


def test_same_seed_same_interval_and_seed_changes_it():
    x = np.random.default_rng(3).uniform(0, 1, 30)
    assert st.bootstrap_mean(x) == st.bootstrap_mean(x)
    assert st.bootstrap_mean(x, seed=1) != st.bootstrap_mean(x, seed=2)


def test_paired_difference_separates_a_small_consistent_gain():
    rng = np.random.default_rng(4)
    base = rng.uniform(0.2, 0.8, 200)  # large spread between tests
    better = {f"t{i}": float(v + 0.02) for i, v in enumerate(base)}
    worse = {f"t{i}": float(v) for i, v in enumerate(base)}
    comparison = st.paired_comparison("a", better, "b", worse)
    assert comparison.verdict == "a better"
    assert comparison.difference.mean == pytest.approx(0.02)
    # Unpaired, the two planners' intervals overlap: only pairing tells them apart.
    ia, ib = st.bootstrap_mean(list(better.values())), st.bootstrap_mean(list(worse.values()))
    assert ia.low < ib.high
    assert st.paired_comparison("b", worse, "a", better).verdict == "a better"


def test_noise_without_a_difference_is_a_tie():
    rng = np.random.default_rng(5)
    a = {f"t{i}": float(v) for i, v in enumerate(rng.uniform(0, 1, 100))}
    b = {k: v + float(rng.choice([-0.05, 0.05])) for k, v in a.items()}
    assert st.paired_comparison("a", a, "b", b).verdict == "tie"


def test_comparison_uses_only_shared_tests_and_all_pairs():
    a = {"x": 1.0, "y": 0.5, "only_a": 0.0}
    b = {"x": 0.5, "y": 0.0, "only_b": 1.0}
    c = st.paired_comparison("a", a, "b", b)
    assert c.difference.n == 2 and c.difference.mean == pytest.approx(0.5)
    pairs = st.all_comparisons({"a": a, "b": b, "c": b})
    assert [(p.first, p.second) for p in pairs] == [("a", "b"), ("a", "c"), ("b", "c")]
    assert pairs[-1].verdict == "tie"


def test_grouped_means_per_type():
    scores = {"t1": 1.0, "t2": 0.0, "t3": 0.5}
    groups = {"t1": "turn", "t2": "turn", "t3": "following"}
    out = st.grouped_means(scores, groups)
    assert list(out) == ["following", "turn"]
    assert out["turn"].mean == pytest.approx(0.5) and out["turn"].n == 2


@pytest.mark.parametrize("bad", [np.zeros((2, 2)), [0.5, float("nan")]])
def test_bad_values_are_rejected(bad):
    with pytest.raises(ValueError, match="bootstrap_mean"):
        st.bootstrap_mean(bad)


def test_no_tests_gives_nan():
    assert st.bootstrap_mean([]).n == 0 and np.isnan(st.bootstrap_mean([]).mean)
