"""ugvedge.stats against hand-computed values (no scipy)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ugvedge.stats import (
    WILSON_Z,
    bootstrap_mean_ci,
    hist_quantile,
    log_hist_quantile,
    mcnemar_exact_p,
    paired_bootstrap_p,
    quantile,
    quantiles,
    wilson_interval,
)


def test_wilson_known_values_and_edges() -> None:
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    # 9/10 at z = 1.96: centre (0.9 + 0.19208) / 1.38416, half 1.96 sqrt(0.009 + 0.0009604) / ...
    lo, hi = wilson_interval(9, 10)
    assert (lo, hi) == pytest.approx((0.5958, 0.9821), abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    # a wider z gives a wider interval
    a, b = wilson_interval(30, 40), wilson_interval(30, 40, z=2.576)
    assert b[0] < a[0] and b[1] > a[1]
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def test_edge_and_simulator_use_the_core_wilson() -> None:
    from edge_service import stats as edge_stats
    from simulator import episodes

    assert episodes.wilson_interval is wilson_interval
    assert edge_stats.wilson_interval is wilson_interval  # one z everywhere
    assert WILSON_Z == 1.96


def test_sample_quantiles_are_nearest_rank() -> None:
    x = [0.004, 0.001, 0.003, 0.002]
    assert quantile(x, 0.5) == 0.002 and quantile(x, 0.51) == 0.003 and quantile(x, 1.0) == 0.004
    assert quantile(x, 0.0) == 0.001 and quantile([], 0.5) is None
    rng = np.random.default_rng(0)
    y = rng.normal(size=1001)
    for q in (0.01, 0.5, 0.9, 0.99):
        assert quantile(y, q) == float(np.percentile(y, q * 100, method="inverted_cdf"))
    assert quantiles(x, (0.5, 0.99, 0.999), scale=1e3) == {"p50": 2.0, "p99": 4.0, "p99.9": 4.0}
    assert quantiles([], (0.5,)) == {"p50": None}
    with pytest.raises(ValueError):
        quantile(x, 50)


def test_histogram_quantiles() -> None:
    h = np.zeros(11, dtype=int)
    h[[2, 5, 10]] = [1, 2, 1]
    assert hist_quantile(h, 0.25) == 2 and hist_quantile(h, 0.5) == 5 and hist_quantile(h, 1) == 10
    assert hist_quantile(np.zeros(5), 0.5) is None
    edges = np.array([1.0, 10.0, 100.0])
    lh = np.array([0, 0, 4, 0])  # four samples in 10..100
    assert log_hist_quantile(lh, edges, 0.5) == pytest.approx(10.0 * 10**0.5)
    assert log_hist_quantile(np.array([3, 0, 0, 0]), edges, 0.5) == 1.0
    assert log_hist_quantile(np.array([0, 0, 0, 2]), edges, 0.5) == 100.0
    assert log_hist_quantile(np.zeros(4), edges, 0.5) is None


@pytest.mark.parametrize(
    ("b", "c", "p"),
    [
        (10, 2, 2 * (1 + 12 + 66) / 4096),  # 0.0385742...
        (2, 10, 2 * (1 + 12 + 66) / 4096),  # symmetric
        (0, 5, 2 / 32),
        (1, 9, 2 * (1 + 10) / 1024),
        (3, 3, 1.0),  # 2 * 42/64 > 1: capped
        (0, 0, 1.0),  # no discordant pair
        (0, 1, 1.0),
    ],
)
def test_mcnemar_exact_known_values(b: int, c: int, p: float) -> None:
    assert mcnemar_exact_p(b, c) == pytest.approx(p, rel=1e-12)


def test_mcnemar_reference_value_and_large_counts() -> None:
    assert mcnemar_exact_p(10, 2) == pytest.approx(0.03857421875, rel=1e-12)
    assert mcnemar_exact_p(0, 60) == pytest.approx(2.0 / 2**60, rel=1e-12)
    # many discordant pairs: exact integer arithmetic, still a probability
    p = mcnemar_exact_p(480, 520)
    assert 0.0 < p < 1.0
    with pytest.raises(ValueError):
        mcnemar_exact_p(-1, 3)


def _standardized(n: int, mean: float, sd: float, seed: int = 3) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=n)
    return mean + sd * (x - x.mean()) / x.std()


def test_paired_bootstrap_p_null_shift_and_determinism() -> None:
    assert paired_bootstrap_p(np.zeros(30)) == 1.0  # every resample mean ties the observed 0
    n_boot = 2000
    strong = _standardized(50, 1.0, 0.1)
    assert paired_bootstrap_p(strong, n_boot=n_boot) == pytest.approx(1 / (n_boot + 1))
    # mean 0.2, sd 1, n 100: z = 2, two-sided normal p = 0.0455
    d = _standardized(100, 0.2, 1.0)
    p = paired_bootstrap_p(d, n_boot=10_000, seed=0)
    assert 0.03 < p < 0.065
    assert paired_bootstrap_p(d, n_boot=10_000, seed=0) == p  # reproducible per seed
    assert paired_bootstrap_p(-d, n_boot=10_000, seed=0) == p  # two-sided: sign does not matter
    # no shift at all: large p
    assert paired_bootstrap_p(_standardized(100, 0.0, 1.0), n_boot=2000) > 0.5
    with pytest.raises(ValueError):
        paired_bootstrap_p([])
    with pytest.raises(ValueError):
        paired_bootstrap_p([1.0, math.nan])


def test_bootstrap_mean_ci() -> None:
    v = _standardized(400, 0.5, 2.0)
    lo, hi = bootstrap_mean_ci(v, n_boot=4000, seed=1)
    half = 1.96 * 2.0 / math.sqrt(400)  # normal-theory half width 0.196
    assert lo < 0.5 < hi
    assert hi - lo == pytest.approx(2 * half, rel=0.1)
    assert bootstrap_mean_ci([-0.3]) == (-0.3, -0.3)
    with pytest.raises(ValueError):
        bootstrap_mean_ci(v, level=1.0)


def test_paired_bootstrap_slope_trend_null_and_pairing() -> None:
    from ugvedge.stats import paired_bootstrap_slope

    rng = np.random.default_rng(0)
    x = np.array([0.01, 0.1, 0.2, 0.3, 0.4, 0.5])
    seed_effect = rng.normal(0.0, 5.0, size=(40, 1))  # large, shared by every setting of a seed
    falling = 20.0 - 10.0 * x + seed_effect + rng.normal(0.0, 0.5, size=(40, 6))
    t = paired_bootstrap_slope(x, falling, n_boot=2000, seed=1)
    assert t["ci95"][0] <= t["slope"] <= t["ci95"][1] < 0 and t["p_value"] < 0.01
    assert abs(t["slope"] - np.polyfit(x, falling.mean(axis=0), 1)[0]) < 1e-9
    # pairing: the seed effect cancels, so the interval is far narrower than the seed spread
    assert t["ci95"][1] - t["ci95"][0] < 2.0
    flat = 20.0 + seed_effect + rng.normal(0.0, 0.5, size=(40, 6))
    f = paired_bootstrap_slope(x, flat, n_boot=2000, seed=1)
    assert f["ci95"][0] < 0 < f["ci95"][1] and f["p_value"] > 0.05
    assert paired_bootstrap_slope(x, flat, n_boot=2000, seed=1) == f  # reproducible by seed
    with pytest.raises(ValueError, match="shape"):
        paired_bootstrap_slope(x, flat[:, :5])
    with pytest.raises(ValueError, match="distinct"):
        paired_bootstrap_slope([0.2, 0.2], flat[:, :2])
