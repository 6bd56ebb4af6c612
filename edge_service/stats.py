"""The edge's statistics: its histogram layout (k exact, T_up in logarithmic bins) over the core's
helpers (``ugvedge.stats``: Wilson interval, histogram and sample percentiles).

Stored statistics are histograms (k is an integer 1..127, so its histogram is exact; T_up uses
fixed logarithmic bins) so that percentiles can be merged across time buckets, pairs and server
restarts without keeping every sample.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ugvedge.stats import hist_quantile, log_hist_quantile, quantile, wilson_interval

__all__ = [
    "K_BINS",
    "T_UP_BINS",
    "T_UP_EDGES_S",
    "exact_percentile",
    "k_percentile",
    "t_up_bin",
    "t_up_percentile",
    "wilson_interval",
]

K_BINS = 128  # index = k (0 unused); k is 1..127
# T_up bin edges in seconds: 10 us .. 10 s, 10 bins per decade (relative bin width ~26%).
T_UP_EDGES_S: np.ndarray = np.logspace(-5, 1, 61)
T_UP_BINS = len(T_UP_EDGES_S) + 1  # bin 0: below 10 us, last bin: above 10 s

k_percentile = hist_quantile  # exact q-quantile of k from its histogram
exact_percentile = quantile  # nearest-rank q-quantile of raw samples (the slot-latency ring)


def t_up_bin(t_up_s: float) -> int:
    """Index of the T_up bin holding ``t_up_s``."""
    return int(np.searchsorted(T_UP_EDGES_S, t_up_s, side="right"))


def t_up_percentile(hist: Sequence[int] | np.ndarray, q: float) -> float | None:
    """q-quantile of T_up from its log-binned histogram (error bounded by the bin width, ~26%)."""
    return log_hist_quantile(hist, T_UP_EDGES_S, q)
