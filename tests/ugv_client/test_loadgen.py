"""The load generator (ugv_client/loadgen): frame sources, result bookkeeping, and a short run of
both worker-driven sources against a real edge (stand-in models) in this process."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import numpy as np
import pytest

from edge_service.background import EdgeInThread
from edge_service.loading import load_models
from ugv_client.loadgen import (
    DEFAULTS,
    LoadResult,
    LoadSpec,
    SyntheticSource,
    TraceError,
    drive,
    make_source,
)
from ugv_client.loadgen.sim import sim_result
from ugvedge.artifacts import ArtifactStore, codec_artifact_name
from ugvedge.config import ROLES

TRACE = Path(__file__).resolve().parents[1] / "data" / "latent_traces_small.npz"


def test_synthetic_source_draws_k_and_slices_its_pool() -> None:
    src = SyntheticSource(k_max=127, seed=3)
    rng = np.random.default_rng(0)
    ks = {src.draw_k(rng, 1, 127) for _ in range(500)}
    assert min(ks) >= 1 and max(ks) <= 127 and len(ks) > 50
    z = src.latent("front", 300, 7)
    assert z.shape == (7,) and np.array_equal(z, src.pool[300 % 256, :7])
    assert not src.follows_edge_k and src.check_join("front", None) is None


def test_make_source_refuses_what_it_cannot_build() -> None:
    with pytest.raises(ValueError, match="frame source"):
        make_source("sim", k_max=127, seed=0)
    with pytest.raises(ValueError, match="trace_path"):
        make_source("trace", k_max=127, seed=0)
    with pytest.raises(TraceError, match="not found"):
        make_source(
            "trace", k_max=127, seed=0, trace_path="/nonexistent.npz", codec_paths={"a": ""}
        )


def test_result_merge_and_losses_count_in_flight_frames(tmp_path: Path) -> None:
    a = LoadResult(pairs=1, frames_sent=10, frames_answered=9, rtt_s=[0.1], k_sum={"front": 5})
    b = LoadResult(pairs=2, frames_sent=4, frames_answered=4, k_sum={"front": 1, "rear": 2})
    a.merge(b)
    assert (a.pairs, a.frames_sent, a.frames_lost) == (3, 14, 1)
    assert a.k_sum == {"front": 6, "rear": 2} and a.mean_k() == {"front": 6 / 7, "rear": 2 / 7}
    (tmp_path / "u1.json").write_text(
        json.dumps({"frames_sent": 5, "rtt_s": [0.01] * 4, "awaiting_downlink": True})
    )
    (tmp_path / "u2.json").write_text(json.dumps({"frames_sent": 3, "rtt_s": [0.02] * 3}))
    r = sim_result([tmp_path / "u1.json", tmp_path / "u2.json", tmp_path / "missing.json"])
    assert (r.frames_sent, r.frames_answered, r.frames_in_flight_at_stop, r.frames_lost) == (
        8,
        7,
        1,
        0,
    )


@pytest.mark.parametrize("source", ["synthetic", "trace"])
def test_both_sources_drive_a_real_edge_and_every_frame_is_answered(
    tmp_path: Path, stand_in_models: Path, dist, source: str
) -> None:
    if source == "trace" and not TRACE.exists():
        pytest.skip("tests/data/latent_traces_small.npz not recorded")
    s = dist.stack_settings(tmp_path, stand_in_models)
    codecs, policies = load_models(s)
    store = ArtifactStore(stand_in_models)
    paths = {r: str(store.path(codec_artifact_name(s, r))) for r in ROLES}
    edge = EdgeInThread(s, codecs=codecs, policies=policies).start()
    try:
        spec = LoadSpec(
            target=f"127.0.0.1:{s.service.edge_port}",
            pair_ids=["lg-0", "lg-1"],
            rate_hz=10.0,
            duration_s=1.0,
            start_at=time.time() + 0.5,
            source=source,
            trace_path=str(TRACE) if source == "trace" else None,
            codec_paths=paths if source == "trace" else None,
            drain_s=3.0,
        )
        res = asyncio.run(drive(spec))
    finally:
        edge.stop()
    assert res.join_failures == 0 and not res.stream_errors, res.stream_errors
    assert res.frames_sent == 2 * 2 * 10 and res.frames_answered == res.frames_sent
    assert len(res.rtt_s) > 0 and res.downlinks >= res.frames_sent / 2
    assert sum(res.k_sum.values()) > 0
    assert DEFAULTS.client_nice == 19  # bench edge and loadtest share it
