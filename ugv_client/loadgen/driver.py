"""The load generator's pairs, worker processes and measured window.

A pair follows the lock-step semantics of docs/EDGE.md: a downlink for slot s answers every
frame of that role with slot <= s (a late frame whose slot was already answered at the deadline
included); its round trip (frame written -> the downlink of its own slot) is timed.
"""

from __future__ import annotations

import asyncio
import json
import math
import multiprocessing as mp
import time
import urllib.request
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ugv_client.loadgen.procstat import cpu_seconds, rss_mb
from ugv_client.loadgen.sources import FrameSource, make_source

ROLES = ("front", "rear")


@dataclass(frozen=True)
class LoadDefaults:
    """The defaults of every load-generating command (`bench edge`, `loadtest`)."""

    rate_hz: float = 10.0  # frames per second per UGV (the slot rate)
    duration_s: float = 10.0
    warmup_s: float = 2.0  # not measured
    clients: int = 2  # load-generator processes
    # niceness of the load-generator processes: on one machine they share the edge's cores, and
    # the edge's own slot latency (what is measured) should not pay for their work
    client_nice: int = 19
    pairs_per_channel: int = 25  # streams of this many pairs share one HTTP/2 connection
    drain_s: float = 5.0  # after the last frame: wait this long at most for missing answers
    join_timeout_s: float = 30.0
    start_delay_s: float = 3.0  # slot 0 this long after the workers start (+ 10 ms per pair)


DEFAULTS = LoadDefaults()


@dataclass
class LoadSpec:
    target: str
    pair_ids: list[str]
    rate_hz: float
    duration_s: float
    start_at: float  # wall clock (time.time()) of slot 0
    source: str = "synthetic"  # ugv_client.loadgen.sources.SOURCES
    seed: int = 0
    k_min: int = 1
    k_max: int = 127
    dtype: str = "float32"
    trace_path: str | None = None  # source "trace"
    codec_paths: dict[str, str] | None = None  # source "trace": role -> the edge's codec .npz
    aligned: bool = False  # every pair ticks at the same instant (burst) instead of random phase
    max_message_bytes: int = 4 * 1024 * 1024
    nice: int = 0  # raise the workers' niceness (DEFAULTS.client_nice in the commands)
    pairs_per_channel: int = DEFAULTS.pairs_per_channel
    drain_s: float = DEFAULTS.drain_s
    join_timeout_s: float = DEFAULTS.join_timeout_s


@dataclass
class LoadResult:
    pairs: int = 0
    frames_sent: int = 0
    frames_answered: int = 0
    downlinks: int = 0
    join_failures: int = 0
    stream_errors: list[str] = field(default_factory=list)
    rtt_s: list[float] = field(default_factory=list)
    send_lag_s: list[float] = field(default_factory=list)
    k_sum: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ROLES, 0))
    # sim pairs: frames written just before their UGV process was stopped (not lost)
    frames_in_flight_at_stop: int = 0

    @property
    def frames_lost(self) -> int:
        return self.frames_sent - self.frames_answered - self.frames_in_flight_at_stop

    def merge(self, other: LoadResult) -> None:
        self.pairs += other.pairs
        self.frames_sent += other.frames_sent
        self.frames_answered += other.frames_answered
        self.downlinks += other.downlinks
        self.join_failures += other.join_failures
        self.frames_in_flight_at_stop += other.frames_in_flight_at_stop
        self.stream_errors.extend(other.stream_errors[:20])
        self.rtt_s.extend(other.rtt_s)
        self.send_lag_s.extend(other.send_lag_s)
        for r in ROLES:
            self.k_sum[r] = self.k_sum.get(r, 0) + other.k_sum.get(r, 0)

    def mean_k(self) -> dict[str, float | None]:
        per_role = self.frames_sent / len(ROLES)
        return {r: (self.k_sum.get(r, 0) / per_role if per_role else None) for r in ROLES}


async def _drive_pair(
    stub: Any,
    pair_id: str,
    spec: LoadSpec,
    source: FrameSource,
    rng: np.random.Generator,
    res: LoadResult,
) -> None:
    import grpc

    from ugvedge import __version__
    from ugvedge.frames import StreamBinding, build_uplink_frame, role_to_proto
    from ugvedge.v1 import edge_pb2

    try:
        joins = {
            r: await stub.Join(
                edge_pb2.JoinRequest(
                    pair_id=pair_id,
                    role=role_to_proto(r),  # type: ignore[arg-type]
                    client_version=f"loadgen-{source.name}/{__version__}",
                    encoder_version=source.encoder_version,
                ),
                timeout=spec.join_timeout_s,
            )
            for r in ROLES
        }
    except Exception as exc:  # noqa: BLE001 - counted and reported
        res.join_failures += 1
        res.stream_errors.append(f"join {pair_id}: {exc}")
        return
    for r in ROLES:
        why = source.check_join(r, joins[r])
        if why:
            res.join_failures += 1
            res.stream_errors.append(f"{pair_id}/{r}: {why}")
            return
    k = {r: int(joins[r].initial_k) for r in ROLES}
    calls = {
        r: stub.Control(
            metadata=StreamBinding(
                token=joins[r].session_token,
                pair_id=pair_id,
                role=r,
                codec_id=joins[r].codec_id,
                codec_version=joins[r].codec_version,
                dtype=spec.dtype,
            ).metadata()
        )
        for r in ROLES
    }
    outstanding: dict[str, dict[int, float]] = {r: {} for r in ROLES}
    answered_upto: dict[str, int] = dict.fromkeys(ROLES, -1)

    async def reader(role: str) -> None:
        call = calls[role]
        out = outstanding[role]
        try:
            while True:
                dl = await call.read()
                if dl is grpc.aio.EOF:
                    return
                res.downlinks += 1
                slot = int(dl.slot)
                answered_upto[role] = max(answered_upto[role], slot)
                now = time.perf_counter()
                for s in [s for s in out if s <= slot]:
                    t = out.pop(s)
                    res.frames_answered += 1
                    if s == slot:
                        res.rtt_s.append(now - t)
                if source.follows_edge_k and spec.k_min <= dl.next_k <= spec.k_max:
                    k[role] = int(dl.next_k)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001
            res.stream_errors.append(f"{pair_id}/{role}: {type(exc).__name__}: {exc}")

    readers = [asyncio.create_task(reader(r)) for r in ROLES]
    n_slots = int(math.floor(spec.duration_s * spec.rate_hz))
    offset = source.pair_offset(rng)
    phase = 0.0 if spec.aligned else float(rng.uniform(0, 1.0 / spec.rate_hz))
    loop = asyncio.get_running_loop()
    t0 = spec.start_at - (time.time() - loop.time()) + phase
    try:
        for slot in range(n_slots):
            delay = t0 + slot / spec.rate_hz - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                res.send_lag_s.append(-delay)
            for r in ROLES:
                if not source.follows_edge_k:
                    k[r] = source.draw_k(rng, spec.k_min, spec.k_max)
                frame = build_uplink_frame(
                    role=r,
                    slot=slot,
                    latent_z=source.latent(r, offset + slot, k[r]),
                    dtype=spec.dtype,
                    goal=source.goal(offset + slot) if r == "front" else None,
                    episode_seed=0,  # no episode: the proxy's channel for layout seed 0
                )
                if slot <= answered_upto[r]:
                    res.frames_answered += 1  # its slot was answered before it went out
                else:
                    outstanding[r][slot] = time.perf_counter()
                res.k_sum[r] += k[r]
                await calls[r].write(frame)
                res.frames_sent += 1
        t_drain = loop.time() + spec.drain_s
        while any(outstanding.values()) and loop.time() < t_drain:
            await asyncio.sleep(0.05)
        for r in ROLES:
            await calls[r].done_writing()
    except Exception as exc:  # noqa: BLE001
        res.stream_errors.append(f"{pair_id}: {type(exc).__name__}: {exc}")
    finally:
        for t in readers:
            t.cancel()
        for c in calls.values():
            c.cancel()


async def drive(spec: LoadSpec) -> LoadResult:
    """Drive ``spec.pair_ids`` against ``spec.target``; returns counts and client-side times."""
    import grpc

    from ugvedge.rpc_options import message_options
    from ugvedge.v1 import edge_pb2_grpc

    source = make_source(
        spec.source,
        k_max=spec.k_max,
        seed=spec.seed,
        trace_path=spec.trace_path,
        codec_paths=spec.codec_paths,
    )
    res = LoadResult(pairs=len(spec.pair_ids))
    opts = message_options(spec.max_message_bytes)
    channels: list[Any] = []
    tasks = []
    for i, pair_id in enumerate(spec.pair_ids):
        if i % spec.pairs_per_channel == 0:
            # distinct channel args so each gets its own HTTP/2 connection
            channels.append(
                grpc.aio.insecure_channel(
                    spec.target, options=[*opts, ("ugvedge.loadgen.channel", len(channels))]
                )
            )
        stub = edge_pb2_grpc.EdgeOffloadStub(channels[-1])
        rng = np.random.default_rng([spec.seed, i])
        tasks.append(asyncio.create_task(_drive_pair(stub, pair_id, spec, source, rng, res)))
    await asyncio.gather(*tasks)
    for ch in channels:
        await ch.close()
    return res


def run_worker(spec_dict: dict[str, Any], out: Any) -> None:
    """Process entry point: drive the load and put the result dict on ``out``."""
    spec = LoadSpec(**spec_dict)
    if spec.nice:
        import os

        os.nice(spec.nice)
    out.put(asdict(asyncio.run(drive(spec))))


def start_time(pairs: int, *, delay_s: float = DEFAULTS.start_delay_s) -> float:
    """Wall clock of slot 0 for ``pairs`` pairs: late enough for every worker to have joined."""
    return time.time() + delay_s + pairs * 0.01


class ClientGroup:
    """Load-generator processes (spawned: no gRPC object exists in this process yet), the pairs
    of ``spec`` dealt round robin, seed ``spec.seed * 1000 + c`` for process c."""

    def __init__(self, spec: LoadSpec, clients: int) -> None:
        self.spec = spec
        ctx = mp.get_context("spawn")
        self._out = ctx.Queue()
        self.procs: list[Any] = []
        for c in range(clients):
            ids = spec.pair_ids[c::clients]
            if not ids:
                continue
            sub = asdict(spec) | {"pair_ids": ids, "seed": spec.seed * 1000 + c}
            p = ctx.Process(target=run_worker, args=(sub, self._out), daemon=True)
            p.start()
            self.procs.append(p)

    def cpu_seconds(self) -> float:
        return sum(cpu_seconds(p.pid) or 0.0 for p in self.procs if p.pid)

    def collect(self, timeout_s: float) -> LoadResult:
        """Wait for every process's result; the merged result."""
        total = LoadResult()
        for _ in self.procs:
            total.merge(LoadResult(**self._out.get(timeout=timeout_s)))
        for p in self.procs:
            p.join(30)
        return total


@dataclass
class Measurement:
    """One run of a ``ClientGroup`` over [start + warm-up, start + duration + two slots]."""

    result: LoadResult
    latency: dict[str, Any]  # the edge's GET /v1/latency over the measured window
    cpu_percent: dict[str, float | None]  # per watched process, over the window
    rss_mb: dict[str, list[float | None]]  # per watched process: start, every 5 s, end
    client_cpu_percent: float
    measured_s: float  # duration - warm-up: the window the edge's latency covers
    clients: int


def get_json(url: str, timeout_s: float = 10.0) -> Any:
    with urllib.request.urlopen(url, timeout=timeout_s) as resp:  # noqa: S310 - local URL
        return json.loads(resp.read())


def measure(
    spec: LoadSpec,
    clients: int,
    *,
    admin: str,
    warmup_s: float,
    watch: dict[str, int | None] | None = None,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.time,
) -> Measurement:
    """Run ``clients`` processes of ``spec`` against the edge whose admin API is ``admin``."""
    watch = dict(watch or {})
    group = ClientGroup(spec, clients)
    end = spec.start_at + spec.duration_s + 2.0 / spec.rate_hz  # the last answers
    sleep(max(0.0, spec.start_at + warmup_s - clock()))
    seq0 = get_json(f"{admin}/v1/latency")["seq"]
    cpu0 = {n: (cpu_seconds(p) if p else None) for n, p in watch.items()}
    client0, t0 = group.cpu_seconds(), clock()
    rss = {n: [rss_mb(p)] for n, p in watch.items()}
    while clock() < end:
        sleep(max(0.0, min(5.0, end - clock())))
        for n, p in watch.items():
            rss[n].append(rss_mb(p))
    lat = get_json(f"{admin}/v1/latency?after_seq={seq0}")
    cpu1 = {n: (cpu_seconds(p) if p else None) for n, p in watch.items()}
    client1, t1 = group.cpu_seconds(), clock()
    dt = max(1e-9, t1 - t0)
    total = group.collect(spec.duration_s + 120)
    cpu = {
        n: (round(100 * (cpu1[n] - c0) / dt, 1) if c0 is not None and cpu1[n] is not None else None)
        for n, c0 in cpu0.items()
    }
    return Measurement(
        result=total,
        latency=lat,
        cpu_percent=cpu,
        rss_mb=rss,
        client_cpu_percent=round(100 * (client1 - client0) / dt, 1),
        measured_s=max(1e-9, spec.duration_s - warmup_s),
        clients=len(group.procs),
    )
