"""The wireless uplink emulator: holds each frame T_up and stamps the channel into it.

- ``link``: per-frame channel decision (bits, g(t), rate, T_up, loss/outage) from the core model.
- ``hold``: precise wall-clock holds on the event loop.
- ``servicer``: the EdgeOffload proxy (Join/ReportEpisode pass through, Control held per frame).
- ``router``: which edge replica serves each pair (rendezvous hashing over the healthy ones).
- ``metrics``: its Prometheus metrics; ``server``: the process; ``sink``: a recording upstream
  for the benchmark and tests.
"""
