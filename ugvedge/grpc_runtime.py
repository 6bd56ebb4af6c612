"""gRPC core settings that must be in place before ``grpc`` is imported, applied by each process
entry point (the `ugvedge` command line, the test session, the tools under tools/perf) with
``configure_grpc_runtime()`` before anything imports grpc.

Why: grpcio 1.85 does socket I/O on its EventEngine threads by default; a message then crosses
three threads (EventEngine reader -> completion-queue poller -> asyncio loop), each hop a futex
wake-up and a context switch. On the 2-core edge machine, a bare grpc.aio server answering
4,000 frames/s (``tools/perf/grpc_echo_floor.py``) uses ~0.8 core with the EventEngine I/O and
~0.6 core without it, and its clients' round-trip p99 falls from 50 ms to 10 ms. Turning the
EventEngine endpoint experiments off makes the polling thread do the socket I/O itself (gRPC's
long-standing epoll path).

**On by default; ``UGVEDGE_GRPC_POLLER_IO=0`` turns it off.** The distributed pair tests run
with it (their start-of-episode race is the rear UGV's World.Status wait, which
``StatusRequest.episode`` closes, not gRPC).

``GRPC_EXPERIMENTS`` is read once, when gRPC loads, and child processes inherit it from the
environment. A ``GRPC_EXPERIMENTS`` already set in the environment wins (``GRPC_EXPERIMENTS=``
keeps gRPC's own defaults). Importing this module (or ``ugvedge``) changes nothing.
"""

from __future__ import annotations

import os
import sys

GRPC_EXPERIMENTS = (
    "-event_engine_listener,-event_engine_client,-event_engine_for_all_other_endpoints"
)

SWITCH = "UGVEDGE_GRPC_POLLER_IO"

_applied = False


def configure_grpc_runtime() -> bool:
    """Set ``GRPC_EXPERIMENTS`` unless the user did or ``UGVEDGE_GRPC_POLLER_IO=0``. False if
    turned off, or if gRPC was loaded already (too late for this process; children spawned
    later still get it)."""
    global _applied
    if os.environ.get(SWITCH, "1") == "0":
        return False
    os.environ.setdefault("GRPC_EXPERIMENTS", GRPC_EXPERIMENTS)
    _applied = _applied or "grpc" not in sys.modules
    return _applied


def grpc_runtime_applied() -> bool:
    """Whether this process's gRPC loaded with this module's experiments setting."""
    return _applied and os.environ.get("GRPC_EXPERIMENTS") == GRPC_EXPERIMENTS
