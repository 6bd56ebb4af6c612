"""k against the gain seen: binning with the one-slot lag, aggregation over episodes, slope."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from training.k_vs_gain import (
    GAIN_BIN_DB,
    MIN_BIN_SLOTS,
    aggregate_k_by_gain,
    bin_centres,
    episode_k_by_gain,
    plot_k_vs_gain,
)


def test_pairs_gain_of_slot_t_with_k_of_slot_t_plus_1() -> None:
    # the k of slot t + 1 answers the gain of slot t; the first k and the last gain pair nothing
    k = {"front": [99, 10, 20, 30], "rear": [1, 1, 1, 1]}
    g = {"front": [-40.0, 0.5, 10.0, 55.0], "rear": [0.0, 0.0, 0.0, 0.0]}
    b = episode_k_by_gain(k, g)
    centres = bin_centres()
    n, ks = np.asarray(b["front"]["n"]), np.asarray(b["front"]["k_sum"])
    assert n.sum() == 3 and ks.sum() == 60
    assert n[0] == 1 and ks[0] == 10  # -40 dB falls in the lowest bin (ends open)
    j = int(np.searchsorted(centres, 0.5))
    assert centres[j] - GAIN_BIN_DB / 2 <= 0.5 < centres[j] + GAIN_BIN_DB / 2
    assert n[j] == 1 and ks[j] == 20
    with pytest.raises(ValueError, match="slots"):
        episode_k_by_gain({"front": [1, 2], "rear": [1]}, {"front": [0.0], "rear": [0.0]})


def _episode(rng: np.random.Generator, slope: float, slots: int = 200) -> dict:
    g = rng.uniform(-15, 15, size=slots)
    k = np.clip(np.round(20 + slope * np.r_[0.0, g[:-1]] + rng.normal(0, 1, slots)), 1, 127)
    return episode_k_by_gain(
        {"front": k.tolist(), "rear": [8] * slots}, {"front": g.tolist(), "rear": g.tolist()}
    )


def test_aggregate_recovers_the_slope_and_flags_no_adaptation() -> None:
    rng = np.random.default_rng(3)
    eps = [_episode(rng, slope=0.5) for _ in range(12)]
    agg = aggregate_k_by_gain(eps, n_boot=300, seed=1)
    front, rear = agg["roles"]["front"], agg["roles"]["rear"]
    assert agg["episodes"] == 12
    assert front["slope_k_per_db"] == pytest.approx(0.5, abs=0.05)
    lo, hi = front["slope_ci95"]
    assert 0 < lo <= front["slope_k_per_db"] <= hi
    # a fixed k does not adapt: slope 0, every bin's mean 8
    assert rear["slope_k_per_db"] == pytest.approx(0.0, abs=1e-12)
    assert all(b["mean_k"] == 8 for b in rear["bins"])
    assert all(b["slots"] >= MIN_BIN_SLOTS for b in front["bins"])
    for b in front["bins"]:
        assert b["ci95"][0] <= b["mean_k"] <= b["ci95"][1]


def test_plot_writes_a_png(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    agg = aggregate_k_by_gain([_episode(rng, 0.3) for _ in range(4)], n_boot=100)
    out = plot_k_vs_gain({"drl": agg}, tmp_path / "k_gain.png", title="t")
    assert out.stat().st_size > 1000
