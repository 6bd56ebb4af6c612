"""Keep the cyclic garbage collector off a latency-critical process's startup heap.

A process that has loaded torch, SB3 policies, gRPC and FastAPI holds ~340k long-lived objects;
one full (generation 2) collection walks all of them: 400-800 ms measured on this 2-core machine
under load (``gc.collect()`` timed after ``load_models``, docs/EDGE.md). CPython runs one whenever
the objects that survived younger collections reach 25% of the long-lived ones, and it stalls
every slot in flight: a tail-latency, not a throughput, problem. ``gc.freeze()`` after startup
moves those objects to a permanent generation the collector never scans; objects created later
are collected as usual.
"""

from __future__ import annotations

import gc
import logging
import time

log = logging.getLogger(__name__)


def freeze_startup_heap() -> dict[str, float]:
    """Collect once, then freeze what survived; returns the counts and the time it took."""
    t0 = time.perf_counter()
    gc.collect()
    gc.freeze()
    info = {"frozen_objects": float(gc.get_freeze_count()), "seconds": time.perf_counter() - t0}
    log.info(
        "gc: froze %d startup objects (%.0f ms); later objects are collected as usual",
        info["frozen_objects"],
        1000 * info["seconds"],
    )
    return info
