"""The load generator: many UGV pairs against one edge (directly or through the proxy), one
harness for `ugvedge bench edge` and `ugvedge loadtest`.

Each pair joins both roles and opens one Control stream per role; every 1/rate seconds (a random
phase per pair, as unsynchronized robots, or all at once with ``aligned``) each role sends the
frame its **frame source** gives for that slot. Sending is open loop: a slow edge shows up as
latency and unanswered frames, not as a slower offered load. The sources:

- ``synthetic`` (`bench edge`): random latent coefficients at a random k per frame; their
  content does not change the edge's cost.
- ``trace`` (`loadtest --mode replay`): latents recorded from real simulator rollouts
  (``models/latent_traces.npz``), LSA-encoded with the k the edge last sent, as the UGV clients
  do after their encoder (closed-loop k, real codec, no physics).
- ``sim`` (`loadtest --mode sim`, `--sim-pairs`): real worlds and UGV client processes (started
  by ``ugvedge_cli.stack.Launcher``); ``sim.sim_result`` counts their frames into the same
  ``LoadResult`` from the stats each UGV process writes on exit.

The synthetic and trace pairs run in worker processes (``ClientGroup``, spawned before any gRPC
object exists), one asyncio loop each, many streams per channel. ``measure`` runs a group over
a warm-up and a measured window and reads the edge's own slot latency for that window.
"""

from __future__ import annotations

from ugv_client.loadgen.driver import (
    DEFAULTS,
    ClientGroup,
    LoadDefaults,
    LoadResult,
    LoadSpec,
    Measurement,
    drive,
    measure,
    run_worker,
)
from ugv_client.loadgen.sources import (
    SOURCES,
    TRACE_FORMAT,
    FrameSource,
    LatentTrace,
    SyntheticSource,
    TraceError,
    TraceSource,
    make_source,
)

__all__ = [
    "DEFAULTS",
    "SOURCES",
    "TRACE_FORMAT",
    "ClientGroup",
    "FrameSource",
    "LatentTrace",
    "LoadDefaults",
    "LoadResult",
    "LoadSpec",
    "Measurement",
    "SyntheticSource",
    "TraceError",
    "TraceSource",
    "drive",
    "make_source",
    "measure",
    "run_worker",
]
