"""gRPC core settings that must be in place before ``grpc`` is imported, for every process.

Why: grpcio 1.85 does socket I/O on its EventEngine threads by default; a message then crosses
three threads (EventEngine reader -> completion-queue poller -> asyncio loop), each hop a futex
wake-up and a context switch. On the 2-core edge machine, a bare grpc.aio server answering
4,000 frames/s (``scripts/grpc_echo_floor.py``) used ~0.8 core with the EventEngine I/O and
~0.6 core without it, and its clients' round-trip p99 fell from 50 ms to 10 ms. Turning the
EventEngine endpoint experiments off makes the polling thread do the socket I/O itself (gRPC's
long-standing epoll path).

**On by default; ``UGVEDGE_GRPC_POLLER_IO=0`` turns it off.** It was opt-in for a while: with
it, the distributed pair test's start-of-episode race came more often (2 of 4 local runs). That
race was the rear UGV's World.Status wait, not gRPC (a reset landing between the rear's first
look and its wait held it 5 s; fixed with ``StatusRequest.episode``), so the setting is the
default again.

``GRPC_EXPERIMENTS`` is read once, when gRPC loads, so this runs from ``ugvedge/__init__`` and
every top-level package imports ``ugvedge`` first. A ``GRPC_EXPERIMENTS`` already set in the
environment wins (``GRPC_EXPERIMENTS=`` keeps gRPC's own defaults).
"""

from __future__ import annotations

import os
import sys

GRPC_EXPERIMENTS = (
    "-event_engine_listener,-event_engine_client,-event_engine_for_all_other_endpoints"
)


SWITCH = "UGVEDGE_GRPC_POLLER_IO"


def configure_grpc_runtime() -> bool:
    """Set ``GRPC_EXPERIMENTS`` unless the user did or ``UGVEDGE_GRPC_POLLER_IO=0``. False if
    turned off, or if gRPC was loaded already (too late for this process; children spawned
    later still get it)."""
    if os.environ.get(SWITCH, "1") == "0":
        return False
    os.environ.setdefault("GRPC_EXPERIMENTS", GRPC_EXPERIMENTS)
    return "grpc" not in sys.modules


def grpc_runtime_applied() -> bool:
    """Whether this process's gRPC loaded with this module's experiments setting."""
    return _applied_at_import and os.environ.get("GRPC_EXPERIMENTS") == GRPC_EXPERIMENTS


_applied_at_import = configure_grpc_runtime()
