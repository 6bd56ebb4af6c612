"""Pure statistics helpers of the edge: Wilson interval (the core one), histogram percentiles,
T_up bins.

Stored statistics are histograms (k is an integer 1..127, so its histogram is exact; T_up uses
fixed logarithmic bins) so that percentiles can be merged across time buckets, pairs and server
restarts without keeping every sample.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ugvedge.stats import wilson_interval as _core_wilson_interval

K_BINS = 128  # index = k (0 unused); k is 1..127
# T_up bin edges in seconds: 10 us .. 10 s, 10 bins per decade (relative bin width ~26%).
T_UP_EDGES_S: np.ndarray = np.logspace(-5, 1, 61)
T_UP_BINS = len(T_UP_EDGES_S) + 1  # bin 0: below 10 us, last bin: above 10 s


# The edge's stats API has always used the exact 97.5% normal quantile, the core's default is
# the rounded 1.96; the edge keeps its z so its reported intervals do not move.
EDGE_WILSON_Z = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = EDGE_WILSON_Z) -> tuple[float, float]:
    """95% Wilson score interval (``ugvedge.stats.wilson_interval``) at the edge's z."""
    return _core_wilson_interval(successes, n, z)


def t_up_bin(t_up_s: float) -> int:
    """Index of the T_up bin holding ``t_up_s``."""
    return int(np.searchsorted(T_UP_EDGES_S, t_up_s, side="right"))


def k_percentile(hist: Sequence[int] | np.ndarray, q: float) -> int | None:
    """Exact q-quantile (0..1, nearest-rank) of integer k from its histogram; None if empty."""
    h = np.asarray(hist, dtype=np.int64)
    n = int(h.sum())
    if n == 0:
        return None
    rank = max(1, math.ceil(q * n))
    return int(np.searchsorted(np.cumsum(h), rank, side="left"))


def t_up_percentile(hist: Sequence[int] | np.ndarray, q: float) -> float | None:
    """q-quantile of T_up from its log-binned histogram, interpolated geometrically inside the
    bin (error bounded by the bin width, ~26%); None if empty."""
    h = np.asarray(hist, dtype=np.int64)
    n = int(h.sum())
    if n == 0:
        return None
    rank = q * n
    cum = np.cumsum(h)
    i = int(np.searchsorted(cum, rank, side="left"))
    i = min(i, len(h) - 1)
    if i == 0:
        return float(T_UP_EDGES_S[0])
    if i >= len(T_UP_EDGES_S):
        return float(T_UP_EDGES_S[-1])
    lo, hi = float(T_UP_EDGES_S[i - 1]), float(T_UP_EDGES_S[i])
    below = float(cum[i - 1]) if i > 0 else 0.0
    frac = (rank - below) / float(h[i]) if h[i] else 0.0
    frac = min(max(frac, 0.0), 1.0)
    return lo * (hi / lo) ** frac


def exact_percentile(samples: Sequence[float] | np.ndarray, q: float) -> float | None:
    """Nearest-rank q-quantile of raw samples (used for the slot-latency ring)."""
    a = np.asarray(samples, dtype=np.float64)
    if a.size == 0:
        return None
    a = np.sort(a)
    rank = max(1, math.ceil(q * a.size))
    return float(a[rank - 1])
