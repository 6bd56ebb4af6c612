"""The gRPC floor of the edge's traffic: a bare grpc.aio EdgeOffload server that answers Join,
writes one Downlink per UplinkFrame and does nothing else (no pairing, no frame checks, no
inference), plus the standard gRPC health service (so the proxy's router can probe it like an
edge replica).

Used by `ugvedge bench edge` (the echo floor it runs under the same load generator and the same
pinning as the edge, reported as ``echo_rtt_ms_*``) and by ``tools/perf/grpc_echo_floor.py``.

The server is its own process: ``command(ready_file)`` is its argv (``sys.executable -c ...``, a
process entry point that applies ``ugvedge/grpc_runtime.py``'s setting before gRPC loads), and
``start_echo`` starts it under a ``Supervisor``/``Launcher`` and waits for its ready file
(``{"pid", "grpc_port"}``), as ``Launcher.start_edge`` does for an edge. SIGTERM stops it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ugvedge_cli.supervisor import Child, Supervisor

ECHO_K = 10  # the k of every echoed downlink and of the Join reply

# The child's entry point: the gRPC runtime setting first, then the server (nothing of gRPC is
# imported by the modules on the way).
_ENTRY = (
    "from ugvedge.grpc_runtime import configure_grpc_runtime; configure_grpc_runtime(); "
    "from ugvedge_cli.bench.echo import main; main()"
)


def _servicer() -> Any:
    from ugvedge.v1 import edge_pb2

    class Echo:
        async def Join(self, request, context):  # noqa: N802 - gRPC method name
            return edge_pb2.JoinReply(
                session_token="t" * 32, codec_id="lsa", codec_version="v", initial_k=ECHO_K,
                strategy=f"fixed:{ECHO_K}", latent_dim=128,
            )  # fmt: skip

        async def ReportEpisode(self, request, context):  # noqa: N802
            return edge_pb2.EpisodeAck(episode_id=1)

        async def Control(self, request_iterator, context):  # noqa: N802
            async for frame in request_iterator:
                dl = edge_pb2.Downlink()
                dl.slot = frame.slot
                dl.command.linear_mps = 0.3
                dl.next_k = ECHO_K
                await context.write(dl)

    return Echo()


async def serve(host: str, port: int, on_started: Callable[[int], None]) -> None:
    """Serve until SIGTERM/SIGINT; ``on_started(bound_port)`` once serving."""
    import grpc
    from grpc_health.v1 import health, health_pb2, health_pb2_grpc

    from ugvedge.lenient_rpc import add_edge_offload
    from ugvedge.v1 import edge_pb2

    server = grpc.aio.server()
    add_edge_offload(_servicer(), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise OSError(f"echo server: cannot bind {host}:{port}")
    await server.start()
    service = edge_pb2.DESCRIPTOR.services_by_name["EdgeOffload"].full_name
    for name in ("", service):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    on_started(bound)
    await stop.wait()
    await server.stop(0.5)


def main(argv: list[str] | None = None) -> None:
    """Process entry point (see ``command``)."""
    p = argparse.ArgumentParser(description="bare grpc.aio EdgeOffload echo server")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--ready-file", type=Path, required=True)
    args = p.parse_args(argv)

    def ready(bound: int) -> None:
        tmp = args.ready_file.with_name(args.ready_file.name + ".tmp")
        tmp.write_text(json.dumps({"pid": os.getpid(), "grpc_port": bound}))
        tmp.replace(args.ready_file)
        print(f"echo: serving on {args.host}:{bound}", file=sys.stderr, flush=True)

    asyncio.run(serve(args.host, args.port, ready))


def command(ready_file: Path, *, host: str = "127.0.0.1", port: int = 0) -> list[str]:
    """The echo server's argv."""
    return [sys.executable, "-c", _ENTRY, "--host", host, "--port", str(port),
            "--ready-file", str(ready_file)]  # fmt: skip


def start_echo(
    sup: Supervisor, name: str = "echo", *, timeout_s: float = 60.0
) -> tuple[Child, dict[str, Any]]:
    """Start the echo server as the child ``name`` of ``sup`` (its log and ready file in
    ``sup.log_dir``) and wait until it serves; the child and ``{"pid", "grpc_port"}``.
    RuntimeError with its last log lines if it exits or is not ready in ``timeout_s``."""
    return sup.start_with_ready_file(name, command, timeout_s)


def thread_ticks(pid: int) -> dict[str, int]:
    """``"<tid> <comm>"`` -> utime + stime clock ticks, for every thread of ``pid``."""
    out = {}
    for t in Path(f"/proc/{pid}/task").iterdir():
        try:
            comm = (t / "comm").read_text().strip()
            fields = (t / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended
            continue
        out[f"{t.name} {comm}"] = int(fields[11]) + int(fields[12])
    return out


def thread_busy(a: dict[str, int], b: dict[str, int], seconds: float) -> dict[str, float]:
    """Percent of a core each thread ran between the ``thread_ticks`` snapshots ``a`` and
    ``b`` taken ``seconds`` apart."""
    hz = os.sysconf("SC_CLK_TCK")
    return {k: 100.0 * (b[k] - a.get(k, 0)) / hz / max(1e-9, seconds) for k in b}
