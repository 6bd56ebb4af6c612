"""Prometheus metrics of one edge server and the exact slot-latency ring behind /v1/latency.

Each server owns its registry (several servers can live in one test process). Base units
(seconds), counters end in ``_total``. Per-pair labels are avoided on purpose: hundreds of pairs
would explode the series count; per-pair figures are in the REST API instead.
"""

from __future__ import annotations

import bisect
import threading
from collections import deque
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge
from prometheus_client.core import CounterMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector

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


class FastCounter:
    """A counter child for the slot path: a plain int on the event loop thread (its only
    writer), read by ``SlotPathMetrics`` at scrape time. Why not prometheus_client's: its
    ``inc`` takes a lock and checks its argument, ~0.4 us, several times per frame."""

    __slots__ = ("value",)

    def __init__(self) -> None:
        self.value = 0.0

    def inc(self, amount: float = 1.0) -> None:
        self.value += amount


class FastHistogram:
    """A histogram child for the slot path (same reason as ``FastCounter``): bisect into plain
    per-bucket counts instead of prometheus_client's locked linear scan."""

    __slots__ = ("bounds", "counts", "sum")

    def __init__(self, bounds: Sequence[float]) -> None:
        self.bounds = [float(b) for b in bounds]
        self.counts = [0] * (len(self.bounds) + 1)  # the last one is +Inf
        self.sum = 0.0

    def observe(self, amount: float) -> None:
        self.counts[bisect.bisect_left(self.bounds, amount)] += 1
        self.sum += amount

    def cumulative(self) -> list[tuple[str, float]]:
        out, acc = [], 0
        for bound, n in zip([*self.bounds, float("inf")], self.counts, strict=True):
            acc += n
            out.append(("+Inf" if bound == float("inf") else repr(bound), float(acc)))
        return out


class SlotPathMetrics(Collector):
    """Exports the slot path's fast counters and histograms as ordinary Prometheus families
    (``<name>_total`` counters; ``_bucket``/``_sum``/``_count`` histograms, ``le`` inclusive)."""

    def __init__(self, ns: str) -> None:
        self.ns = ns
        self.counters: dict[str, tuple[str, str, dict[str, FastCounter]]] = {}
        self.histograms: dict[str, tuple[str, str, dict[str, FastHistogram]]] = {}

    def counter(
        self, name: str, doc: str, label: str, values: Sequence[str]
    ) -> dict[str, FastCounter]:
        children = {v: FastCounter() for v in values}
        self.counters[name] = (doc, label, children)
        return children

    def histogram(
        self,
        name: str,
        doc: str,
        bounds: Sequence[float],
        label: str = "",
        values: Sequence[str] = ("",),
    ) -> dict[str, FastHistogram]:
        children = {v: FastHistogram(bounds) for v in values}
        self.histograms[name] = (doc, label, children)
        return children

    def collect(self) -> Iterator[Any]:
        for name, (doc, label, children) in self.counters.items():
            fam = CounterMetricFamily(f"{self.ns}_{name}", doc, labels=[label])
            for v, c in children.items():
                fam.add_metric([v], c.value)
            yield fam
        for name, (doc, label, hchildren) in self.histograms.items():
            labels = [label] if label else []
            hfam = HistogramMetricFamily(f"{self.ns}_{name}", doc, labels=labels)
            for v, h in hchildren.items():
                hfam.add_metric([v] if label else [], h.cumulative(), sum_value=h.sum)
            yield hfam

    def describe(self) -> Iterator[Any]:
        return iter(())  # families are known only when collected; no duplicate-name check


class EdgeMetrics:
    """All counters, gauges and histograms the edge exports on /metrics."""

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        ns = "ugvedge_edge"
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
        self.frames_dropped_late = Counter(
            "frames_dropped_late",
            "Frames arriving after their slot was processed",
            namespace=ns,
            registry=r,
        )
        self.downlinks_undeliverable = Counter(
            "downlinks_undeliverable",
            "Downlinks for a role with no open stream",
            namespace=ns,
            registry=r,
        )
        self.downlinks_resent = Counter(
            "downlinks_resent",
            "Downlinks of a processed slot sent again to a stream that attached after it, "
            "answering that stream's late frame",
            namespace=ns,
            registry=r,
        )
        self.episodes = Counter(
            "episodes", "Episodes reported", ["outcome"], namespace=ns, registry=r
        )
        self.inference_errors = Counter(
            "inference_errors", "Batches whose inference failed", namespace=ns, registry=r
        )
        self.sessions = Gauge("sessions", "Live sessions", namespace=ns, registry=r)
        self.streams = Gauge("streams", "Open Control streams", namespace=ns, registry=r)
        self.pairs = Gauge("pairs", "Known pairs", namespace=ns, registry=r)
        self.latency_ring = LatencyRing(200_000)
        # the slot path's metrics (several updates per frame): lock-free, see FastCounter
        hot = self.slot_path = SlotPathMetrics(ns)
        r.register(hot)
        roles = ("front", "rear")
        self.received_by_role = hot.counter(
            "frames_received", "Uplink frames accepted", "role", roles
        )
        self.late_by_role = hot.counter(
            "frames_late",
            "Slots processed without this role's frame (its last latent reused)",
            "role",
            roles,
        )
        self.sent_by_role = hot.counter("downlinks_sent", "Downlinks written", "role", roles)
        self.slots_by_path = hot.counter(
            "slots_processed",
            "Pair slots processed",
            "path",
            ("complete", "deadline", "superseded", "lost"),
        )
        self.slot_latency = hot.histogram(
            "slot_latency_seconds",
            "Both frames of a slot in -> both downlinks written",
            _LATENCY_BUCKETS,
        )[""]
        self.inference_seconds = hot.histogram(
            "inference_seconds", "One batch through pi1, pi2 (and pi3)", _LATENCY_BUCKETS
        )[""]
        self.batch_size = hot.histogram("batch_size", "Slots per inference batch", _BATCH_BUCKETS)[
            ""
        ]
        self.k_by_role = hot.histogram("k", "k of received frames", _K_BUCKETS, "role", roles)
        self.t_up_by_role = hot.histogram(
            "t_up_seconds",
            "Stamped uplink latency of received frames",
            _T_UP_BUCKETS,
            "role",
            roles,
        )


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
