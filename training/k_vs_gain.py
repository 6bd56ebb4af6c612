"""Does a k strategy adapt to the channel? k chosen against the gain seen, per role.

Why: under ``rayleigh`` (and ``markov``) a good k decision spends bits when the link is strong
and saves them when it is weak, so the k chosen should fall as the gain the edge last saw
falls. A per-episode success rate cannot show that; the pairs (gain seen at slot t, k sent at
slot t + 1) can. The decision reads the gain one slot late, which is exactly what these pairs
hold (``EpisodeStats.gain_trace`` / ``k_trace``).

Per episode the pairs are binned (``GAIN_BIN_DB`` wide, ends open) into counts and sums of k:
a few hundred bytes per record instead of the traces. Over episodes, ``aggregate_k_by_gain``
gives per bin the slot-weighted mean k with a percentile bootstrap 95% interval that resamples
whole episodes (slots of one episode are not independent), and the slot-weighted least-squares
slope of k on gain (k per dB) with its own episode bootstrap: a positive slope whose interval
excludes 0 is "k falls as the gain falls".
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from training.figures import save_figure
from ugvedge.config import ROLES

GAIN_BIN_DB = 3.0
GAIN_RANGE_DB = (-30.0, 30.0)  # the outer bins take everything beyond
MIN_BIN_SLOTS = 20  # bins with fewer pairs are dropped from the plot and the slope


def bin_edges() -> np.ndarray:
    lo, hi = GAIN_RANGE_DB
    return np.arange(lo, hi + GAIN_BIN_DB / 2, GAIN_BIN_DB)


def bin_centres() -> np.ndarray:
    e = bin_edges()
    return (e[:-1] + e[1:]) / 2.0


def episode_k_by_gain(
    k_trace: Mapping[str, Sequence[int]], gain_trace: Mapping[str, Sequence[float]]
) -> dict[str, dict[str, list[float]]]:
    """One episode's pairs binned: {role: {"n": [...], "k_sum": [...]}} per gain bin (lists of
    ``len(bin_centres())``). The pair is (gain of slot t, k of slot t + 1)."""
    edges = bin_edges()
    nbins = len(edges) - 1
    out: dict[str, dict[str, list[float]]] = {}
    for r in ROLES:
        k = np.asarray(k_trace.get(r, []), dtype=np.float64)
        g = np.asarray(gain_trace.get(r, []), dtype=np.float64)
        if k.shape != g.shape:
            raise ValueError(f"{r}: k_trace has {k.size} slots, gain_trace {g.size}")
        g_seen, k_next = g[:-1], k[1:]
        idx = np.clip(np.searchsorted(edges, g_seen, side="right") - 1, 0, nbins - 1)
        n = np.bincount(idx, minlength=nbins).astype(np.float64)
        ks = np.bincount(idx, weights=k_next, minlength=nbins)
        out[r] = {"n": n.astype(int).tolist(), "k_sum": [round(float(x), 3) for x in ks]}
    return out


def _slope(centres: np.ndarray, n: np.ndarray, k_sum: np.ndarray) -> float | None:
    """Slot-weighted least-squares slope of mean k on bin centre over the bins with enough
    pairs (None when fewer than two such bins)."""
    keep = n >= MIN_BIN_SLOTS
    if keep.sum() < 2:
        return None
    x, w, y = centres[keep], n[keep], k_sum[keep] / n[keep]
    xm = (w * x).sum() / w.sum()
    ym = (w * y).sum() / w.sum()
    den = (w * (x - xm) ** 2).sum()
    return float((w * (x - xm) * (y - ym)).sum() / den) if den > 0 else None


def aggregate_k_by_gain(
    binned: Sequence[Mapping[str, Mapping[str, Sequence[float]]]],
    *,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, Any]:
    """Per role over episodes: per-bin slots and mean k (95% CI over episodes) and the slope
    of k on gain in k/dB (95% CI). ``binned``: ``episode_k_by_gain`` of each episode."""
    centres = bin_centres()
    rng = np.random.default_rng(seed)
    m = len(binned)
    out: dict[str, Any] = {"episodes": m, "bin_db": GAIN_BIN_DB, "roles": {}}
    idx = rng.integers(0, m, size=(n_boot, m)) if m else np.zeros((0, 0), dtype=int)
    for r in ROLES:
        n = np.asarray([b[r]["n"] for b in binned], dtype=np.float64).reshape(m, len(centres))
        ks = np.asarray([b[r]["k_sum"] for b in binned], dtype=np.float64).reshape(m, len(centres))
        tot_n, tot_k = n.sum(axis=0), ks.sum(axis=0)
        bn, bk = n[idx].sum(axis=1), ks[idx].sum(axis=1)  # (n_boot, bins)
        with np.errstate(invalid="ignore", divide="ignore"):
            boot_mean = bk / bn
        bins = []
        for j, c in enumerate(centres):
            if tot_n[j] < MIN_BIN_SLOTS:
                continue
            col = boot_mean[:, j]
            col = col[np.isfinite(col)]
            lo, hi = np.quantile(col, [0.025, 0.975]) if col.size else (np.nan, np.nan)
            bins.append(
                {
                    "gain_db": float(c),
                    "slots": int(tot_n[j]),
                    "mean_k": float(tot_k[j] / tot_n[j]),
                    "ci95": [float(lo), float(hi)],
                }
            )
        slope = _slope(centres, tot_n, tot_k)
        boots = [_slope(centres, bn[i], bk[i]) for i in range(len(idx))]
        boots_a = np.asarray([b for b in boots if b is not None], dtype=np.float64)
        ci = np.quantile(boots_a, [0.025, 0.975]).tolist() if boots_a.size else [None, None]
        out["roles"][r] = {"bins": bins, "slope_k_per_db": slope, "slope_ci95": ci}
    return out


def plot_k_vs_gain(
    by_strategy: Mapping[str, Mapping[str, Any]], path: str | Path, title: str = ""
) -> Path:
    """One panel per role: mean k (95% CI over episodes) against the gain seen, a line per
    strategy, with its slope in the legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(ROLES), figsize=(11, 4.2), sharey=True)
    for ax, r in zip(axes, ROLES, strict=True):
        for i, (name, agg) in enumerate(by_strategy.items()):
            role = agg["roles"][r]
            bins = role["bins"]
            if not bins:
                continue
            x = np.asarray([b["gain_db"] for b in bins])
            y = np.asarray([b["mean_k"] for b in bins])
            lo = np.asarray([b["ci95"][0] for b in bins])
            hi = np.asarray([b["ci95"][1] for b in bins])
            s = role["slope_k_per_db"]
            ci = role["slope_ci95"]
            label = f"{name} ({agg['episodes']} ep)"
            if s is not None and ci[0] is not None:
                label += f": {s:+.2f} k/dB [{ci[0]:+.2f}, {ci[1]:+.2f}]"
            ax.errorbar(
                x, y, yerr=[y - lo, hi - y], fmt="o-", color=f"C{i}", capsize=3, label=label
            )
        ax.set_title(f"{r} UGV")
        ax.set_xlabel(f"gain the edge saw at slot t [dB] (bins of {GAIN_BIN_DB:g} dB)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("k sent at slot t + 1 (mean, 95% CI over episodes)")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, dpi=120)
