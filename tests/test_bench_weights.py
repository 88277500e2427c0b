"""The standard errors of pipelines/bench_weights.py: hand-made per-pair errors whose sampling spread is known."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def bench(load_pipeline):
    return load_pipeline("bench_weights")


def test_standard_error_of_the_mean_is_the_spread_over_view_pairs(bench):
    """One error per view pair, 100 pairs: the bootstrap standard error of the mean is std / sqrt(100)."""
    values = np.arange(100, dtype=float)
    row = bench.with_standard_errors({"a": [np.array([v]) for v in values]}, num_draws=2000)["a"]
    assert row["mean"] == pytest.approx(49.5) and row["count"] == 100
    assert row["se"]["mean"] == pytest.approx(values.std() / 10, rel=0.08)
    assert row["se"]["median"] > 0 and row["se"]["p90"] > 0


def test_matches_of_one_pair_move_together(bench):
    """Ten pairs of 50 equal errors each: 500 matches but ten independent units, so the standard error is
    the ten pairs' spread, not 500 matches' (a bootstrap over matches would give about sqrt(50) x less)."""
    pairs = [np.full(50, float(v)) for v in range(10)]
    se = bench.with_standard_errors({"a": pairs}, num_draws=2000)["a"]["se"]["mean"]
    assert se == pytest.approx(np.arange(10).std() / np.sqrt(10), rel=0.1)


def test_paired_difference_to_the_baseline(bench):
    """A method 0.1 px worse on every match than the baseline: difference +0.1 on every statistic, with a
    paired standard error of 0 however much the pairs themselves spread; the baseline gets no difference."""
    rng = np.random.default_rng(1)
    base = [rng.gamma(2.0, 0.2, int(n)) for n in rng.integers(20, 80, 30)]
    per_pair = {"v9": base, "cand": [e + 0.1 for e in base], "unrefined": [e * 3 for e in base]}
    table = bench.with_standard_errors(per_pair, {"cand": "v9"}, num_draws=300)
    diff = table["cand"]["vs_baseline"]
    assert diff["baseline"] == "v9"
    for name in ("median", "p90", "mean"):
        assert diff[name] == pytest.approx(0.1, abs=1e-9)
        assert diff[f"{name}_se"] == pytest.approx(0.0, abs=1e-9)
        assert table["cand"]["se"][name] > 0.005  # unpaired, the pairs' spread shows
    assert "vs_baseline" not in table["v9"] and "vs_baseline" not in table["unrefined"]


def test_same_draws_reproduce_and_unequal_pairs_are_refused(bench):
    per_pair = {"a": [np.array([1.0, 2.0]), np.array([3.0]), np.array([0.5, 4.0])]}
    first = bench.with_standard_errors(per_pair, num_draws=50)
    assert first == bench.with_standard_errors(per_pair, num_draws=50)
    assert first != bench.with_standard_errors(per_pair, num_draws=50, seed=1)
    with pytest.raises(ValueError, match="different numbers of view pairs"):
        bench.with_standard_errors({"a": per_pair["a"], "b": per_pair["a"][:2]})
