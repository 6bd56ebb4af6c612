"""Prometheus metrics of one edge server and the exact slot-latency ring behind /v1/latency.

Each server owns its registry (several servers can live in one test process). Base units
(seconds), counters end in ``_total``. Per-pair labels are avoided on purpose: hundreds of pairs
would explode the series count; per-pair figures are in the REST API instead.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from edge_service.stats import exact_percentile

_LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.002,
    0.003,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.02,
    0.03,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
)
_T_UP_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
_K_BUCKETS = (1, 2, 4, 8, 16, 24, 32, 48, 64, 96, 127)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)


class EdgeMetrics:
    """All counters, gauges and histograms the edge exports on /metrics."""

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        ns = "ugvedge_edge"
        self.frames_received = Counter(
            "frames_received", "Uplink frames accepted", ["role"], namespace=ns, registry=r
        )
        self.frames_rejected = Counter(
            "frames_rejected",
            "Uplink frames refused with a gRPC status",
            ["code"],
            namespace=ns,
            registry=r,
        )
        self.frames_duplicate = Counter(
            "frames_duplicate",
            "Frames repeating the last slot (dropped)",
            namespace=ns,
            registry=r,
        )
        self.frames_out_of_order = Counter(
            "frames_out_of_order",
            "Frames older than the last slot (refused)",
            namespace=ns,
            registry=r,
        )
        self.frames_late = Counter(
            "frames_late",
            "Slots processed without this role's frame (its last latent reused)",
            ["role"],
            namespace=ns,
            registry=r,
        )
        self.frames_dropped_late = Counter(
            "frames_dropped_late",
            "Frames arriving after their slot was processed",
            namespace=ns,
            registry=r,
        )
        self.downlinks_sent = Counter(
            "downlinks_sent", "Downlinks written", ["role"], namespace=ns, registry=r
        )
        self.downlinks_undeliverable = Counter(
            "downlinks_undeliverable",
            "Downlinks for a role with no open stream",
            namespace=ns,
            registry=r,
        )
        self.slots_processed = Counter(
            "slots_processed", "Pair slots processed", ["path"], namespace=ns, registry=r
        )
        self.episodes = Counter(
            "episodes", "Episodes reported", ["outcome"], namespace=ns, registry=r
        )
        self.inference_errors = Counter(
            "inference_errors", "Batches whose inference failed", namespace=ns, registry=r
        )
        self.slot_latency = Histogram(
            "slot_latency_seconds",
            "Both frames of a slot in -> both downlinks written",
            namespace=ns,
            registry=r,
            buckets=_LATENCY_BUCKETS,
        )
        self.inference_seconds = Histogram(
            "inference_seconds",
            "One batch through pi1, pi2 (and pi3)",
            namespace=ns,
            registry=r,
            buckets=_LATENCY_BUCKETS,
        )
        self.batch_size = Histogram(
            "batch_size",
            "Slots per inference batch",
            namespace=ns,
            registry=r,
            buckets=_BATCH_BUCKETS,
        )
        self.k = Histogram(
            "k", "k of received frames", ["role"], namespace=ns, registry=r, buckets=_K_BUCKETS
        )
        self.t_up = Histogram(
            "t_up_seconds",
            "Stamped uplink latency of received frames",
            ["role"],
            namespace=ns,
            registry=r,
            buckets=_T_UP_BUCKETS,
        )
        self.sessions = Gauge("sessions", "Live sessions", namespace=ns, registry=r)
        self.streams = Gauge("streams", "Open Control streams", namespace=ns, registry=r)
        self.pairs = Gauge("pairs", "Known pairs", namespace=ns, registry=r)
        self.latency_ring = LatencyRing(200_000)
        # labelled children resolved once: .labels() costs more than the increment itself
        roles = ("front", "rear")
        self.received_by_role = {r: self.frames_received.labels(r) for r in roles}
        self.late_by_role = {r: self.frames_late.labels(r) for r in roles}
        self.sent_by_role = {r: self.downlinks_sent.labels(r) for r in roles}
        self.k_by_role = {r: self.k.labels(r) for r in roles}
        self.t_up_by_role = {r: self.t_up.labels(r) for r in roles}
        paths = ("complete", "deadline", "superseded", "lost")
        self.slots_by_path = {p: self.slots_processed.labels(p) for p in paths}


class LatencyRing:
    """The last N slot latencies with sequence numbers, for exact percentiles over a window
    (``after_seq``): the load benchmark reads it before and after its measured interval."""

    def __init__(self, size: int) -> None:
        self._values: deque[float] = deque(maxlen=size)
        self._seq = 0
        self._lock = threading.Lock()

    def resize(self, size: int) -> None:
        with self._lock:
            self._values = deque(self._values, maxlen=size)

    def add(self, seconds: float) -> None:
        with self._lock:
            self._values.append(seconds)
            self._seq += 1

    def summary(self, after_seq: int = 0) -> dict[str, Any]:
        with self._lock:
            seq = self._seq
            n_new = max(0, seq - max(0, after_seq))
            n_take = min(n_new, len(self._values))
            vals = np.asarray(list(self._values)[len(self._values) - n_take :], dtype=np.float64)
        return {
            "seq": seq,
            "count": int(vals.size),
            "truncated": n_new > n_take,
            "mean_s": float(vals.mean()) if vals.size else None,
            "p50_s": exact_percentile(vals, 0.50),
            "p90_s": exact_percentile(vals, 0.90),
            "p99_s": exact_percentile(vals, 0.99),
            "max_s": float(vals.max()) if vals.size else None,
        }
