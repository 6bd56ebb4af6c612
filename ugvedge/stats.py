"""The project's statistics, in one place: binomial intervals, paired tests, percentiles.

Everything that reports a success rate or compares two strategies calls these, so an interval or
a p value means the same thing in the eval JSON, the edge's stats API and the frontier.

- ``wilson_interval``: Wilson score interval of a binomial proportion. Chosen over the normal
  approximation because it stays inside [0, 1] and is sound for small episode counts and success
  rates near 1, which is where this project's strategies sit.
- ``mcnemar_exact_p``: exact McNemar test for paired binary outcomes (success of two strategies
  on the same seeds). Only the discordant seeds carry information; under H0 each discordant seed
  is a fair coin, so the exact two-sided binomial test on them is used (no chi-square
  approximation, which is poor for the handful of discordant seeds a 100-episode run gives).
- ``paired_bootstrap_p`` / ``bootstrap_mean_ci``: for per-episode continuous figures (the mean
  per-slot r3), whose distribution is skewed by failed episodes, so no normality is assumed.
- ``quantile`` / ``quantiles``: nearest-rank percentiles of raw samples (latencies, round trips,
  timings): the reported p99 is a value that was measured, never an interpolation between two.
- ``hist_quantile`` / ``log_hist_quantile``: percentiles from histograms (the edge stores k and
  T_up as histograms so that they merge across time buckets, pairs and restarts).

Core module: numpy and the standard library only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

_BOOT_CHUNK_VALUES = 4_000_000  # resampled values held in memory at once

WILSON_Z = 1.96  # the z of every 95% interval the project reports


def wilson_interval(successes: int, n: int, z: float = WILSON_Z) -> tuple[float, float]:
    """Wilson score interval of ``successes`` out of ``n`` (95% with the default z).

    (0, 1) when n == 0: no episodes say nothing about the rate."""
    if n <= 0:
        return (0.0, 1.0)
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in 0..n={n}, got {successes}")
    phat = successes / n
    denom = 1.0 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n)) / denom
    # at 0 or n successes the bound is exactly 0 or 1 (the sum above can miss it by an ulp)
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return (lo, hi)


def mcnemar_exact_p(b: int, c: int) -> float:
    """Two-sided exact McNemar p value on the discordant pairs ``b`` and ``c``.

    b = seeds where only the first strategy succeeded, c = where only the second did.
    p = min(1, 2 P(X <= min(b, c))), X ~ Bin(b + c, 1/2); 1.0 when b + c = 0 (no discordant
    seed: no evidence either way). The binomial sum is exact integer arithmetic, divided once."""
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be >= 0, got b={b}, c={c}")
    n = int(b) + int(c)
    if n == 0:
        return 1.0
    k = min(int(b), int(c))
    tail = sum(math.comb(n, i) for i in range(k + 1))
    return min(1.0, 2 * tail / 2**n)


def _bootstrap_means(values: np.ndarray, n_boot: int, seed: int) -> np.ndarray:
    """``n_boot`` means of resamples (with replacement) of ``values``, reproducible by seed."""
    n = values.shape[0]
    rng = np.random.default_rng(seed)
    rows = max(1, _BOOT_CHUNK_VALUES // n)
    out = np.empty(n_boot, dtype=np.float64)
    for start in range(0, n_boot, rows):
        m = min(rows, n_boot - start)
        out[start : start + m] = values[rng.integers(0, n, size=(m, n))].mean(axis=1)
    return out


def _as_sample(values: Sequence[float] | np.ndarray, n_boot: int) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if a.size == 0:
        raise ValueError("need at least one value")
    if not np.isfinite(a).all():
        raise ValueError("values must be finite")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    return a


def paired_bootstrap_p(
    diffs: Sequence[float] | np.ndarray, n_boot: int = 10_000, seed: int = 0
) -> float:
    """Two-sided bootstrap p value for H0: mean(diffs) = 0, diffs = per-seed paired differences.

    The differences are centred (so the resampling distribution obeys H0), resampled ``n_boot``
    times, and p = (1 + #{|bootstrap mean| >= |observed mean|}) / (1 + n_boot): the +1
    correction counts the observed sample as one of the resamples, so p is never 0."""
    d = _as_sample(diffs, n_boot)
    observed = float(d.mean())
    boot = _bootstrap_means(d - observed, n_boot, seed)
    # a resample mean equal to |observed| in exact arithmetic may land a rounding error below it
    tol = 1e-12 * max(1.0, float(np.abs(d).max()))
    hits = int(np.count_nonzero(np.abs(boot) >= abs(observed) - tol))
    return (hits + 1) / (n_boot + 1)


def bootstrap_mean_ci(
    values: Sequence[float] | np.ndarray,
    n_boot: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
) -> tuple[float, float]:
    """Percentile bootstrap interval of mean(values) at ``level`` (one value: (v, v))."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    a = _as_sample(values, n_boot)
    if a.size == 1:
        return (float(a[0]), float(a[0]))
    boot = _bootstrap_means(a, n_boot, seed)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(boot, [alpha, 1.0 - alpha])
    return (float(lo), float(hi))


def paired_bootstrap_slope(
    x: Sequence[float] | np.ndarray,
    y: Sequence[Sequence[float]] | np.ndarray,
    n_boot: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, Any]:
    """Least-squares slope of the per-setting means of ``y`` against ``x``, with a paired
    bootstrap interval and two-sided p value.

    ``y[i, j]`` is seed i's value under setting j (every setting run on the same seeds), so a
    resample draws whole seeds (rows) and keeps the pairing; the slope of each resample's column
    means gives the percentile interval, and p = 2 * min(share <= 0, share >= 0) (the +1
    correction as in ``paired_bootstrap_p``), so a trend is shown when the interval excludes 0."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    xs = np.asarray(x, dtype=np.float64).reshape(-1)
    ys = np.asarray(y, dtype=np.float64)
    if ys.ndim != 2 or ys.shape[1] != xs.size or ys.shape[0] < 1:
        raise ValueError(f"y must be (seeds, {xs.size}), got shape {ys.shape}")
    if xs.size < 2 or np.ptp(xs) == 0.0:
        raise ValueError("need at least two distinct x")
    if not (np.isfinite(xs).all() and np.isfinite(ys).all()):
        raise ValueError("values must be finite")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    xc = (xs - xs.mean()) / float(((xs - xs.mean()) ** 2).sum())
    # the slope is linear in the column means: slope = xc @ mean(rows) = mean(rows @ xc), so a
    # resample of whole seeds is a bootstrap mean of each seed's own projection onto xc
    per_seed = ys @ xc
    slope = float(per_seed.mean())
    boot = _bootstrap_means(per_seed, n_boot, seed)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(boot, [alpha, 1.0 - alpha])
    below = (int(np.count_nonzero(boot <= 0.0)) + 1) / (n_boot + 1)
    above = (int(np.count_nonzero(boot >= 0.0)) + 1) / (n_boot + 1)
    return {
        "slope": slope,
        "ci95": [float(lo), float(hi)],
        "p_value": min(1.0, 2 * min(below, above)),
    }


# -- percentiles ---------------------------------------------------------------------------------
def quantile(samples: Sequence[float] | np.ndarray, q: float) -> float | None:
    """Nearest-rank ``q``-quantile (q in [0, 1]) of raw samples; None when there are none.

    The smallest sample with at least ``q`` of the samples at or below it (numpy's
    ``inverted_cdf``)."""
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"q must be in [0, 1], got {q}")
    a = np.asarray(samples, dtype=np.float64).reshape(-1)
    if a.size == 0:
        return None
    rank = max(1, math.ceil(q * a.size))
    return float(np.partition(a, rank - 1)[rank - 1])


def quantile_key(q: float) -> str:
    """``p50`` for 0.5, ``p99`` for 0.99, ``p99.9`` for 0.999: the name of a percentile."""
    return f"p{round(q * 100, 6):g}"


def quantiles(
    samples: Sequence[float] | np.ndarray,
    qs: Sequence[float] = (0.5, 0.99),
    *,
    scale: float = 1.0,
    ndigits: int | None = 3,
) -> dict[str, float | None]:
    """``{"p50": ..., "p99": ...}``: nearest-rank quantiles of ``samples`` times ``scale`` (1e3:
    seconds to milliseconds), rounded to ``ndigits`` (None: not rounded); None when empty."""
    out: dict[str, float | None] = {}
    for q in qs:
        v = quantile(samples, q)
        if v is not None:
            v = v * scale
            if ndigits is not None:
                v = round(v, ndigits)
        out[quantile_key(q)] = v
    return out


def hist_quantile(hist: Sequence[int] | np.ndarray, q: float) -> int | None:
    """Exact nearest-rank ``q``-quantile of an integer variable from its histogram (``hist[v]``
    = how often v occurred); None if empty."""
    h = np.asarray(hist, dtype=np.int64)
    n = int(h.sum())
    if n == 0:
        return None
    rank = max(1, math.ceil(q * n))
    return int(np.searchsorted(np.cumsum(h), rank, side="left"))


def log_hist_quantile(
    hist: Sequence[int] | np.ndarray, edges: Sequence[float] | np.ndarray, q: float
) -> float | None:
    """``q``-quantile from a histogram over logarithmic bins (``hist[0]``: below ``edges[0]``,
    ``hist[i]``: ``edges[i-1]..edges[i]``, the last: above ``edges[-1]``), interpolated
    geometrically inside the bin (error bounded by the bin width); None if empty."""
    h = np.asarray(hist, dtype=np.int64)
    e = np.asarray(edges, dtype=np.float64)
    n = int(h.sum())
    if n == 0:
        return None
    rank = q * n
    cum = np.cumsum(h)
    i = min(int(np.searchsorted(cum, rank, side="left")), len(h) - 1)
    if i == 0:
        return float(e[0])
    if i >= len(e):
        return float(e[-1])
    lo, hi = float(e[i - 1]), float(e[i])
    below = float(cum[i - 1])
    frac = (rank - below) / float(h[i]) if h[i] else 0.0
    frac = min(max(frac, 0.0), 1.0)
    return lo * (hi / lo) ** frac


def bucket_quantile(buckets: Sequence[tuple[float, float]], q: float) -> float | None:
    """Prometheus ``histogram_quantile`` over cumulative (le, count) buckets: linear
    interpolation inside the bucket holding the q-quantile; beyond the last finite bound, that
    bound (as Prometheus answers); None without observations."""
    bs = sorted(buckets)
    if not bs or bs[-1][1] <= 0:
        return None
    rank = q * bs[-1][1]
    lo_le, lo_c = 0.0, 0.0
    for le, c in bs:
        if c >= rank:
            if math.isinf(le):
                return lo_le
            return lo_le + (le - lo_le) * ((rank - lo_c) / (c - lo_c) if c > lo_c else 1.0)
        lo_le, lo_c = le, c
    return lo_le
