"""The proxy's own Prometheus metrics, on their own registry and HTTP port.

A registry per proxy (not the process-global one) so that tests and benchmarks can run several
proxies in one process and read exact counts.
"""

from __future__ import annotations

import logging
import threading
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

from uplink_proxy.link import Admission

log = logging.getLogger(__name__)

# Holds: the paper's T_up spans ~1 ms (+30 dB) to ~0.2 s (-30 dB) at k = 127.
HOLD_BUCKETS_S = (
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
)  # fmt: skip
# Hold error (measured hold - T_up): signed, mostly within a millisecond of zero.
ERROR_BUCKETS_S = (
    -0.005, -0.002, -0.001, -0.0005, -0.0001, 0.0, 0.0001, 0.0005, 0.001, 0.002, 0.005, 0.01,
    0.02, 0.05,
)  # fmt: skip


class ProxyMetrics:
    """Counters and histograms of one proxy; ``serve(host, port)`` exposes them over HTTP."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.frames_forwarded = Counter(
            "ugvedge_proxy_frames_forwarded",
            "Uplink frames held T_up and forwarded upstream",
            ["role"],
            registry=r,
        )
        self.frames_dropped = Counter(
            "ugvedge_proxy_frames_dropped",
            "Uplink frames dropped: loss = emulated frame loss, outage = T_up beyond the max hold",
            ["role", "reason"],
            registry=r,
        )
        # bytes, Prometheus' base unit of data (promtool check metrics); N_b = 8 x this
        self.frame_bytes = Counter(
            "ugvedge_proxy_forwarded_bytes",
            "Serialized size in bytes (stamp excluded) of the forwarded uplink frames",
            ["role"],
            unit="bytes",
            registry=r,
        )
        self.hold_seconds = Histogram(
            "ugvedge_proxy_hold_seconds",
            "Measured hold of a forwarded frame: arrival at the proxy to upstream write",
            buckets=HOLD_BUCKETS_S,
            registry=r,
        )
        self.hold_error_seconds = Histogram(
            "ugvedge_proxy_hold_error_seconds",
            "Measured hold minus the computed T_up (signed)",
            buckets=ERROR_BUCKETS_S,
            registry=r,
        )
        self.frames_invalid = Counter(
            "ugvedge_proxy_frames_invalid",
            "Uplink requests that were no valid UplinkFrame (answered INVALID_ARGUMENT)",
            registry=r,
        )
        self.order_waits = Counter(
            "ugvedge_proxy_order_waits",
            "Frames sent after their own deadline because the previous frame of the stream "
            "was still held (order is kept per stream)",
            registry=r,
        )
        self.streams_open = Gauge(
            "ugvedge_proxy_streams_open", "Control streams currently proxied", registry=r
        )
        # routing over edge replicas (uplink_proxy/router.py)
        self.replica_healthy = Gauge(
            "ugvedge_proxy_replica_healthy",
            "Edge replica health as the proxy's probes see it: 1 = pairs are placed on it, "
            "0 = out of the healthy set",
            ["replica"],
            registry=r,
        )
        self.replica_evicted_calls = Counter(
            "ugvedge_proxy_replica_evicted_calls",
            "Open calls (Control streams, Join/ReportEpisode in flight) the proxy ended because "
            "their edge replica left the healthy set or the replica list",
            ["replica"],
            registry=r,
        )
        self._http: WSGIServer | None = None
        self._thread: threading.Thread | None = None

    def forwarded(self, adm: Admission, hold_s: float, waited: bool) -> None:
        self.frames_forwarded.labels(adm.role).inc()
        self.frame_bytes.labels(adm.role).inc(adm.bits / 8)  # N_b is whole bytes x 8
        self.hold_seconds.observe(hold_s)
        self.hold_error_seconds.observe(hold_s - adm.t_up_s)
        if waited:
            self.order_waits.inc()

    def dropped(self, adm: Admission) -> None:
        self.frames_dropped.labels(adm.role, adm.drop or "unknown").inc()

    def value(self, name: str, labels: dict[str, str] | None = None) -> float:
        """A sample's current value (0 if absent), e.g. for tests and the benchmark."""
        v = self.registry.get_sample_value(name, labels or {})
        return 0.0 if v is None else float(v)

    # -- HTTP --------------------------------------------------------------------------------
    def serve(self, host: str, port: int) -> int:
        """Serve /metrics on ``host:port`` (0 = any free port) in a daemon thread; the bound
        port is returned. OSError if the port is taken."""
        self._http, self._thread = start_http_server(port, addr=host, registry=self.registry)
        bound = int(self._http.server_port)
        log.info("proxy metrics on http://%s:%d/metrics", host, bound)
        return bound

    def close(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
