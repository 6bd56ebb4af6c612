"""`ugvedge bench proxy`: how precisely the real proxy holds frames for T_up.

One process, one event loop, loopback sockets: N pairs x 2 roles concurrent Control streams ->
the real proxy (``uplink_proxy.server``) -> a recording upstream sink. Each stream behaves like a
UGV: it sends a frame, waits for the downlink, sends the next (slots 0, 1, 2, ...). The gain of a
slot is the seeded channel's (levels mode, -30..30 dB); k cycles through the k grid per gain level
so every (gain, k) cell is covered. All frames are built before the timed run.

Measured hold = the upstream sink's receive time minus the proxy's arrival time of that frame
(both ``perf_counter`` in this process), so it includes the proxy -> upstream hop; the proxy's own
figure (arrival -> just before its upstream write) and the client -> upstream figure (which adds
the client -> proxy hop) are reported beside it. Error = measured hold - computed T_up.
Target (DESIGN.md section 9): p99 over frames of |error| / max(2 ms, 5% of T_up) <= 1.
"""

from __future__ import annotations

import asyncio
import os
import secrets
import time
from collections import defaultdict
from typing import Annotated, Any

import numpy as np
import typer

from ugvedge.channel import ShannonChannel, episode_channel
from ugvedge.codec import LsaCodec
from ugvedge.config import ROLES, Settings
from ugvedge.frames import StreamBinding, build_uplink_frame
from ugvedge.stats import quantile, quantiles
from ugvedge.v1 import edge_pb2
from ugvedge_cli.bench import app
from ugvedge_cli.common import fail, settings_from, write_json

DEFAULT_K = "1,2,4,8,16,32,64,96,127"
TARGET_ABS_S = 0.002
TARGET_REL = 0.05


def _parse_k(text: str, k_min: int, k_max: int) -> list[int]:
    try:
        ks = sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        fail(f"--k-values must be comma-separated integers, got {text!r}")
    if not ks or ks[0] < k_min or ks[-1] > k_max:
        fail(f"--k-values must lie in {k_min}..{k_max}, got {text!r}")
    return ks


def _plan(
    s: Settings, pairs: int, slots_per_stream: int, k_values: list[int], codec: LsaCodec
) -> dict[tuple[str, str], list[edge_pb2.UplinkFrame]]:
    """Every stream's frames, slot by slot, k cycling per gain level."""
    rng = np.random.default_rng(s.channel.seed)
    plan = {}
    for p in range(pairs):
        pair_id = f"bench-{p:04d}"
        ch = ShannonChannel(episode_channel(s.channel, 0), pair_id)  # the proxy's, seed 0
        for role in ROLES:
            seen: dict[float, int] = defaultdict(int)
            frames = []
            for slot in range(slots_per_stream):
                g = ch.gain_db(role, slot)
                k = k_values[seen[g] % len(k_values)]
                seen[g] += 1
                frames.append(
                    build_uplink_frame(
                        role=role,
                        slot=slot,
                        latent_z=rng.normal(size=k).astype(np.float32),
                        dtype=s.codec.dtype,
                        goal=(8.0, 0.3, -0.1) if role == "front" else None,
                        episode_seed=0,  # no episode: the proxy's channel for layout seed 0
                    )
                )
            plan[(pair_id, role)] = frames
    return plan


async def _run(
    s: Settings, plan: dict[tuple[str, str], list[Any]], codec: LsaCodec
) -> dict[str, Any]:
    import grpc

    from ugvedge.v1 import edge_pb2_grpc
    from uplink_proxy.hold import now
    from uplink_proxy.server import start_proxy_server
    from uplink_proxy.servicer import ForwardRecord
    from uplink_proxy.sink import RecordingSink, start_sink

    records: list[ForwardRecord] = []
    sent: dict[tuple[str, int, int], float] = {}
    sink = RecordingSink()
    sink_server, sink_port = await start_sink(s, sink)
    proxy = await start_proxy_server(
        s,
        host="127.0.0.1",
        port=0,
        upstream_target=f"127.0.0.1:{sink_port}",
        serve_metrics=False,
        on_forward=records.append,
    )
    channel = grpc.aio.insecure_channel(f"127.0.0.1:{proxy.port}")
    stub = edge_pb2_grpc.EdgeOffloadStub(channel)

    async def stream(pair_id: str, role: str, frames: list[Any]) -> None:
        binding = StreamBinding(
            token=secrets.token_urlsafe(24),
            pair_id=pair_id,
            role=role,
            codec_id=codec.codec_id,
            codec_version=codec.version,
            dtype=s.codec.dtype,
        )
        call = stub.Control(metadata=binding.metadata())
        for f in frames:
            sent[(pair_id, role, int(f.slot))] = now()
            await call.write(f)
            down = await call.read()
            if down is grpc.aio.EOF or down.slot != f.slot:
                raise RuntimeError(f"stream {pair_id}: expected downlink {f.slot}, got {down}")
        await call.done_writing()
        await call.code()

    t0, cpu0 = now(), time.process_time()
    try:
        await asyncio.gather(*(stream(p, r, frames) for (p, r), frames in plan.items()))
    finally:
        wall, cpu = now() - t0, time.process_time() - cpu0
        order_waits = proxy.metrics.value("ugvedge_proxy_order_waits_total")
        await channel.close()
        await proxy.stop(0)
        await sink_server.stop(0)
    return {
        "records": records,
        "received": sink.received,
        "sent": sent,
        "wall_s": wall,
        "cpu_s": cpu,
        "order_waits": order_waits,
    }


def _q(x: np.ndarray, q: float, scale: float = 1e3, ndigits: int = 4) -> float | None:
    """Nearest-rank quantile of ``x`` times ``scale`` (s -> ms), rounded."""
    v = quantile(x, q)
    return None if v is None else round(v * scale, ndigits)


def _stats_ms(x: np.ndarray) -> dict[str, float | None]:
    return {
        **quantiles(x, (0.5, 0.99), scale=1e3, ndigits=4),
        "abs_p99": _q(np.abs(x), 0.99),
        "max": round(float(x.max() * 1e3), 4),
        "min": round(float(x.min() * 1e3), 4),
    }


@app.command("proxy")
def bench_proxy(
    ctx: typer.Context,
    json_path: Annotated[
        str | None, typer.Option("--json", help="write the result JSON here ('-' = stdout)")
    ] = None,
    pairs: Annotated[
        int, typer.Option("--pairs", min=1, help="concurrent pairs (2 streams each)")
    ] = 4,
    slots: Annotated[
        int, typer.Option("--slots", min=1, help="frames per stream (one per slot)")
    ] = 190,
    k_values: Annotated[
        str, typer.Option("--k-values", help="comma-separated k grid, cycled per gain level")
    ] = DEFAULT_K,
    spin_ms: Annotated[
        float | None,
        typer.Option("--spin-ms", min=0.0, help="hold's polling tail (default: service)"),
    ] = None,
) -> None:
    """Measure the proxy's hold minus the computed T_up over gains -30..30 dB and k 1..127."""
    s = settings_from(
        ctx,
        channel={"mode": "levels", "loss_prob": 0.0},
        service={"proxy_spin_s": None if spin_ms is None else spin_ms / 1e3},
    )
    ks = _parse_k(k_values, s.codec.k_min, s.codec.k_max)
    codec = LsaCodec.fit(np.random.default_rng(0).random((512, s.codec.latent_dim), np.float32))
    plan = _plan(s, pairs, slots, ks, codec)
    try:
        raw = asyncio.run(_run(s, plan, codec))
    except (OSError, RuntimeError) as exc:
        fail(f"proxy benchmark failed: {exc}")
    result = _summarize(s, raw, pairs, ks)
    if json_path is None:
        for key in ("frames", "streams", "delay_err_ms_p50", "delay_err_ms_p99",
                    "abs_err_ms_p99", "target_met"):  # fmt: skip
            typer.echo(f"{key}: {result[key]}")
    else:
        write_json(result, json_path)


def _summarize(s: Settings, raw: dict[str, Any], pairs: int, ks: list[int]) -> dict[str, Any]:
    by_key = {}
    for r in raw["records"]:
        a = r.admission
        by_key[(a.pair_id, a.role, a.slot)] = r
    t_up, upstream_err, own_err, client_err, gains, kk = [], [], [], [], [], []
    for rec in raw["received"]:
        f = rec.frame
        key = (rec.pair_id, rec.role, int(f.slot))
        r = by_key[key]
        tu = r.admission.t_up_s
        t_up.append(tu)
        upstream_err.append(rec.received_s - r.arrival_s - tu)
        own_err.append(r.error_s)
        client_err.append(rec.received_s - raw["sent"][key] - tu)
        gains.append(r.admission.gain_db)
        kk.append(int(f.k))
    t_up_a = np.array(t_up)
    err = np.array(upstream_err)
    bound = np.maximum(TARGET_ABS_S, TARGET_REL * t_up_a)
    ratio = np.abs(err) / bound
    gains_a, k_a = np.array(gains), np.array(kk)
    by_gain = {}
    for g in sorted(set(gains)):
        m = gains_a == g
        by_gain[f"{g:g}"] = {
            "frames": int(m.sum()),
            "t_up_ms_mean": round(float(t_up_a[m].mean() * 1e3), 4),
            "err_ms_p50": _q(err[m], 0.5),
            "err_ms_p99": _q(err[m], 0.99),
        }
    cells = {(g, k) for g, k in zip(gains, kk, strict=True)}
    load = os.getloadavg()
    return {
        "benchmark": "proxy",
        "frames": int(len(err)),
        "pairs": pairs,
        "streams": 2 * pairs,
        "delay_err_ms_p50": _q(err, 0.5),
        "delay_err_ms_p99": _q(err, 0.99),
        "abs_err_ms_p99": _q(np.abs(err), 0.99),
        "rel_abs_err_p99": _q(np.abs(err) / t_up_a, 0.99, scale=1.0, ndigits=5),
        "target": "p99 of |err| / max(2 ms, 5% of T_up) <= 1",
        "target_ratio_p99": _q(ratio, 0.99, scale=1.0),
        "target_frames_within": round(float(np.mean(ratio <= 1.0)), 5),
        "target_met": bool((quantile(ratio, 0.99) or 0.0) <= 1.0),
        "measured_as": (
            "upstream sink receive time - proxy arrival time - computed T_up, perf_counter in one "
            "process (includes the proxy->upstream loopback hop)"
        ),
        "proxy_own_err_ms": _stats_ms(np.array(own_err)),
        "client_to_upstream_err_ms": _stats_ms(np.array(client_err)),
        "t_up_ms": {
            "min": round(float(t_up_a.min() * 1e3), 4),
            "p50": _q(t_up_a, 0.5),
            "max": round(float(t_up_a.max() * 1e3), 4),
        },
        "gains_db": sorted({float(g) for g in gains}),
        "k_values": ks,
        "k_range": [int(k_a.min()), int(k_a.max())],
        "gain_k_cells_covered": len(cells),
        "by_gain_db": by_gain,
        "order_waits": int(raw["order_waits"]),
        "spin_ms": s.service.proxy_spin_s * 1e3,
        "wall_s": round(raw["wall_s"], 3),
        "process_cpu_s": round(raw["cpu_s"], 3),  # client + proxy + sink, all in this process
        "cpu_count": os.cpu_count(),
        "load_avg_1m": round(load[0], 2),
        "note": (
            "client, proxy and sink share one event loop and one process on loopback; "
            "timings as measured and noisy when the CPU is shared with other work"
        ),
    }
