"""The slot path's lock-free metrics export as ordinary Prometheus families."""

from __future__ import annotations

from prometheus_client import generate_latest
from prometheus_client.parser import text_string_to_metric_families

from edge_service.metrics import EdgeMetrics, FastHistogram


def test_histogram_buckets_are_inclusive_and_cumulative() -> None:
    h = FastHistogram([1, 2, 4])
    for v in (0.5, 1, 1.5, 4, 9):
        h.observe(v)
    assert h.cumulative() == [("1.0", 2.0), ("2.0", 3.0), ("4.0", 4.0), ("+Inf", 5.0)]
    assert h.sum == 16.0


def test_exposition_has_the_same_names_and_labels_as_before() -> None:
    m = EdgeMetrics()
    m.received_by_role["front"].inc()
    m.received_by_role["front"].inc()
    m.sent_by_role["rear"].inc()
    m.slots_by_path["deadline"].inc()
    m.k_by_role["rear"].observe(16)
    m.slot_latency.observe(0.004)
    text = generate_latest(m.registry).decode()
    fams = {f.name: f for f in text_string_to_metric_families(text)}
    samples = {
        (s.name, tuple(sorted(s.labels.items()))): s.value for f in fams.values() for s in f.samples
    }
    assert samples[("ugvedge_edge_frames_received_total", (("role", "front"),))] == 2
    assert samples[("ugvedge_edge_downlinks_sent_total", (("role", "rear"),))] == 1
    assert samples[("ugvedge_edge_slots_processed_total", (("path", "deadline"),))] == 1
    assert samples[("ugvedge_edge_k_bucket", (("le", "16.0"), ("role", "rear")))] == 1
    assert samples[("ugvedge_edge_k_bucket", (("le", "8.0"), ("role", "rear")))] == 0
    assert samples[("ugvedge_edge_slot_latency_seconds_count", ())] == 1
    assert samples[("ugvedge_edge_slot_latency_seconds_sum", ())] == 0.004
    assert fams["ugvedge_edge_k"].type == "histogram"
    assert fams["ugvedge_edge_frames_received"].type == "counter"
