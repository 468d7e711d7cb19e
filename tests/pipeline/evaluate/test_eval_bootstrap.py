import numpy as np
import pytest

from pipeline.evaluate.bootstrap import bootstrap_means, miss_counts, paired_differences
from pipeline.evaluate.errors import EvaluationError


def constructed(s=3000, shift=-0.2, noise=0.5, seed=0):
    """A baseline and a method whose per-scenario differences average exactly ``shift``."""
    rng = np.random.default_rng(seed)
    base = rng.gamma(2.0, 0.5, size=s)
    e = rng.normal(scale=noise, size=s)
    return base, base + shift + (e - e.mean())


def test_interval_contains_the_true_difference_and_has_the_right_width():
    base, method = constructed()
    d = paired_differences({"minFDE6": base}, {"m": {"minFDE6": method}})["m"]["minFDE6"]
    assert d.difference == pytest.approx(-0.2)
    assert d.low < -0.2 < d.high
    # A percentile interval of a mean: about 2 * 1.96 * sd / sqrt(S) wide.
    width = 2 * 1.96 * (method - base).std() / np.sqrt(len(base))
    assert d.high - d.low == pytest.approx(width, rel=0.15)
    assert d.baseline == pytest.approx(base.mean())
    assert d.method == pytest.approx(method.mean())
    assert d.relative == pytest.approx(-0.2 / base.mean())


def test_interval_excludes_zero_only_for_a_real_difference():
    base, better = constructed(shift=-0.2)
    _, same = constructed(shift=0.0)
    diffs = paired_differences({"x": base}, {"better": {"x": better}, "same": {"x": same}})
    assert diffs["better"]["x"].high < 0
    assert diffs["same"]["x"].low < 0 < diffs["same"]["x"].high


def test_deterministic_and_seeded():
    base, method = constructed(s=500)
    rows = {"m": {"a": method, "b": method * 2}}
    one = paired_differences({"a": base, "b": base}, rows, n_resamples=300, seed=5)
    two = paired_differences({"a": base, "b": base}, rows, n_resamples=300, seed=5)
    other = paired_differences({"a": base, "b": base}, rows, n_resamples=300, seed=6)
    assert one == two
    assert one["m"]["a"].low != other["m"]["a"].low


def test_bootstrap_means_resamples_rows():
    values = np.stack([np.full(50, 3.0), np.arange(50.0)], axis=1)
    means = bootstrap_means(values, n_resamples=450, seed=1)  # > one chunk of resamples
    assert means.shape == (450, 2)
    np.testing.assert_allclose(means[:, 0], 3.0)
    assert means[:, 1].min() >= 0 and means[:, 1].max() <= 49
    assert abs(means[:, 1].mean() - 24.5) < 1.0 and means[:, 1].std() > 0
    with pytest.raises(EvaluationError):
        bootstrap_means(np.zeros((0, 2)))


def test_miss_counts():
    base = np.array([3.0, 3.0, 1.0, 1.0, 2.5, 2.0])
    method = np.array([1.0, 2.5, 3.0, 1.0, 2.0, 2.1])
    c = miss_counts(base, method)
    assert (c.baseline_miss_method_hit, c.baseline_hit_method_miss, c.both_miss,
            c.num_scenarios) == (2, 2, 1, 6)


def test_unpaired_rows_raise():
    with pytest.raises(EvaluationError, match="paired"):
        paired_differences({"a": np.zeros(5)}, {"m": {"a": np.zeros(4)}})
    with pytest.raises(EvaluationError, match="lacks"):
        paired_differences({"a": np.zeros(5)}, {"m": {"b": np.zeros(5)}})
    with pytest.raises(EvaluationError, match="paired"):
        miss_counts(np.zeros(3), np.zeros(4))
