"""The wireless uplink emulator: holds each frame T_up and stamps the channel into it.

- ``link``: per-frame channel decision (bits, g(t), rate, T_up, loss/outage) from the core model.
- ``hold``: precise wall-clock holds on the event loop.
- ``servicer``: the EdgeOffload proxy (Join/ReportEpisode pass through, Control held per frame).
- ``metrics``: its Prometheus metrics; ``server``: the process; ``sink``: a recording upstream
  for the benchmark and tests.
"""

import ugvedge  # noqa: F401 - gRPC runtime settings before grpc loads (grpc_runtime.py)
