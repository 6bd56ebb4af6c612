"""Episode loop and summaries: Wilson intervals, reasons, seed order."""

from __future__ import annotations

import pytest

from simulator.episodes import EpisodeResult, run_episodes, summarize, wilson_interval
from ugvedge.config import SimSettings


def test_wilson_interval_known_values() -> None:
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    lo, hi = wilson_interval(100, 100)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.9630, abs=1e-4)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)


def _res(seed: int, reason: str, slots: int) -> EpisodeResult:
    return EpisodeResult(
        seed, reason == "success", reason, slots, 10.0, 1, 0.5, 40.0, 20.0, 5.0, 3.0
    )


def test_summarize_counts_reasons() -> None:
    out = summarize([_res(1, "success", 100), _res(2, "box_dropped", 20), _res(3, "success", 200)])
    assert out["episodes"] == 3 and out["successes"] == 2
    assert out["success_rate"] == pytest.approx(2 / 3)
    assert out["reasons"] == {"success": 2, "box_dropped": 1}
    assert out["mean_slots_success"] == 150.0
    assert 0.0 < out["ci95"][0] < 2 / 3 < out["ci95"][1] < 1.0


def test_run_episodes_in_seed_order() -> None:
    sim = SimSettings(max_slots=30)  # short: these time out, which is fine here
    res = run_episodes(sim, "expert", [200_002, 200_000], progress=False)
    assert [r.seed for r in res] == [200_002, 200_000]
    assert all(r.reason == "timeout" and r.slots == 30 for r in res)
    with pytest.raises(ValueError, match="unknown controller"):
        run_episodes(sim, "nope", [1], progress=False)
