"""The gRPC floor of the edge's traffic: a bare grpc.aio EdgeOffload server (Join answered,
one Downlink written per UplinkFrame, no pairing, no inference; ugvedge_cli/bench/echo.py)
under the benchmark's load generator; prints the server's per-thread CPU and the clients' round
trips. `ugvedge bench edge` runs the same server, pinned like the edge, before every edge run
(`echo_rtt_ms_p99` in its JSON).

Usage: [UGVEDGE_GRPC_POLLER_IO=0] .venv/bin/python tools/perf/grpc_echo_floor.py [PAIRS]
(the variable: gRPC I/O on the polling thread, ugvedge/grpc_runtime.py)
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

from ugvedge.grpc_runtime import configure_grpc_runtime
from ugvedge.stats import quantile

configure_grpc_runtime()  # this script is a process entry point: before grpc loads


def main(pairs: int) -> None:
    from ugv_client.loadgen import ClientGroup, LoadSpec
    from ugvedge_cli.bench.echo import start_echo, thread_busy, thread_ticks
    from ugvedge_cli.supervisor import Supervisor

    with tempfile.TemporaryDirectory(prefix="grpc-echo-floor-") as tmp:
        sup = Supervisor(Path(tmp))
        try:
            _, info = start_echo(sup)
            start = time.time() + 3.0
            spec = LoadSpec(
                target=f"127.0.0.1:{info['grpc_port']}", pair_ids=[f"p-{i}" for i in range(pairs)],
                rate_hz=10, duration_s=12, start_at=start, seed=0, nice=19,
            )  # fmt: skip
            group = ClientGroup(spec, 2)
            time.sleep(max(0.0, start + 4 - time.time()))
            t0, a = time.time(), thread_ticks(info["pid"])
            time.sleep(5)
            t1, b = time.time(), thread_ticks(info["pid"])
            total = group.collect(120)
        finally:
            sup.stop_all()
    busy = thread_busy(a, b, t1 - t0)
    print(f"GRPC_EXPERIMENTS={os.environ.get('GRPC_EXPERIMENTS')!r} pairs={pairs}")
    for k, v in sorted(busy.items(), key=lambda kv: -kv[1]):
        if v >= 1:
            print(f"  server thread {k}: {v:.0f}% of a core")
    rtt = [1000 * x for x in total.rtt_s]
    print(
        f"  frames sent {total.frames_sent}, answered {total.frames_answered}, client round "
        f"trip p50/p99 {quantile(rtt, 0.5) or 0:.2f}/{quantile(rtt, 0.99) or 0:.2f} ms"
    )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 200)
