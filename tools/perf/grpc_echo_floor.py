"""The gRPC floor of the edge's traffic: a bare grpc.aio EdgeOffload server (Join answered,
one Downlink written per UplinkFrame, no pairing, no inference) under the benchmark's load
generator; prints the server's per-thread CPU and the clients' round trips.

Usage: [UGVEDGE_GRPC_POLLER_IO=0] .venv/bin/python tools/perf/grpc_echo_floor.py [PAIRS]
(the variable: gRPC I/O on the polling thread, ugvedge/grpc_runtime.py)
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

from ugvedge.grpc_runtime import configure_grpc_runtime
from ugvedge.stats import quantile

configure_grpc_runtime()  # this script is a process entry point: before grpc loads


def _serve(port_q: mp.Queue) -> None:
    import grpc

    from ugvedge.lenient_rpc import add_edge_offload
    from ugvedge.v1 import edge_pb2

    class Echo:
        async def Join(self, request, context):  # noqa: N802 - gRPC method name
            return edge_pb2.JoinReply(
                session_token="t" * 32, codec_id="lsa", codec_version="v", initial_k=10,
                strategy="fixed:10", latent_dim=128,
            )  # fmt: skip

        async def ReportEpisode(self, request, context):  # noqa: N802
            return edge_pb2.EpisodeAck(episode_id=1)

        async def Control(self, request_iterator, context):  # noqa: N802
            async for frame in request_iterator:
                dl = edge_pb2.Downlink()
                dl.slot = frame.slot
                dl.command.linear_mps = 0.3
                dl.next_k = 10
                await context.write(dl)

    async def main() -> None:
        server = grpc.aio.server()
        add_edge_offload(Echo(), server)
        port_q.put(server.add_insecure_port("127.0.0.1:0"))
        await server.start()
        await server.wait_for_termination()

    asyncio.run(main())


def _thread_ticks(pid: int) -> dict[str, int]:
    out = {}
    for t in Path(f"/proc/{pid}/task").iterdir():
        comm = (t / "comm").read_text().strip()
        fields = (t / "stat").read_text().rsplit(")", 1)[1].split()
        out[f"{t.name} {comm}"] = int(fields[11]) + int(fields[12])
    return out


def main(pairs: int) -> None:
    from ugv_client.loadgen import LoadSpec, run_worker

    ctx = mp.get_context("spawn")
    port_q: mp.Queue = ctx.Queue()
    server = ctx.Process(target=_serve, args=(port_q,), daemon=True)
    server.start()
    port = port_q.get(timeout=60)
    out: mp.Queue = ctx.Queue()
    start = time.time() + 3.0
    workers = []
    for c in range(2):
        spec = LoadSpec(
            target=f"127.0.0.1:{port}", pair_ids=[f"p{c}-{i}" for i in range(pairs // 2)],
            rate_hz=10, duration_s=12, start_at=start, seed=c, nice=19,
        )  # fmt: skip
        w = ctx.Process(target=run_worker, args=(spec.__dict__, out))
        w.start()
        workers.append(w)
    time.sleep(start + 4 - time.time())
    t0, a = time.time(), _thread_ticks(server.pid)
    time.sleep(5)
    t1, b = time.time(), _thread_ticks(server.pid)
    res = [out.get(timeout=120) for _ in workers]
    server.terminate()
    hz = os.sysconf("SC_CLK_TCK")
    busy = {k: 100 * (b[k] - a.get(k, 0)) / hz / (t1 - t0) for k in b}
    print(f"GRPC_EXPERIMENTS={os.environ.get('GRPC_EXPERIMENTS')!r} pairs={pairs}")
    for k, v in sorted(busy.items(), key=lambda kv: -kv[1]):
        if v >= 1:
            print(f"  server thread {k}: {v:.0f}% of a core")
    rtt = [1000 * x for r in res for x in r["rtt_s"]]
    print(
        f"  frames sent {sum(r['frames_sent'] for r in res)}, answered "
        f"{sum(r['frames_answered'] for r in res)}, client round trip p50/p99 "
        f"{quantile(rtt, 0.5) or 0:.2f}/{quantile(rtt, 0.99) or 0:.2f} ms"
    )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 200)
