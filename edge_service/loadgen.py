"""Load generator for the edge: N UGV pairs of real gRPC clients sending well-formed frames.

Each pair joins both roles and opens one Control stream per role; every 1/rate seconds (a random
phase per pair, as unsynchronized robots) each role sends a frame with a random k (synthetic
latent coefficients: their content does not change the edge's cost) built by
ugvedge.frames.build_uplink_frame. Sending is open loop: a slow edge shows up as latency and
unanswered frames, not as a slower offered load. Runs in worker processes (spawned before any
gRPC object exists), one asyncio loop each, many streams per channel.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass
class LoadSpec:
    target: str
    pair_ids: list[str]
    rate_hz: float
    duration_s: float
    start_at: float  # wall clock (time.time()) of slot 0
    seed: int = 0
    k_min: int = 1
    k_max: int = 127
    dtype: str = "float32"
    pairs_per_channel: int = 25
    drain_s: float = 5.0  # after the last frame: wait this long at most for missing answers
    aligned: bool = False  # every pair ticks at the same instant (burst) instead of random phase
    max_message_bytes: int = 4 * 1024 * 1024
    nice: int = 0  # raise the workers' niceness so the co-located load steals less from the edge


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

    def merge(self, other: LoadResult) -> None:
        self.pairs += other.pairs
        self.frames_sent += other.frames_sent
        self.frames_answered += other.frames_answered
        self.downlinks += other.downlinks
        self.join_failures += other.join_failures
        self.stream_errors.extend(other.stream_errors[:20])
        self.rtt_s.extend(other.rtt_s)
        self.send_lag_s.extend(other.send_lag_s)


async def _drive_pair(
    stub: Any,
    pair_id: str,
    spec: LoadSpec,
    rng: np.random.Generator,
    pool: np.ndarray,
    res: LoadResult,
) -> None:
    import grpc

    from ugvedge.frames import StreamBinding, build_uplink_frame, role_to_proto
    from ugvedge.v1 import edge_pb2

    roles = ("front", "rear")
    try:
        joins = {
            r: await stub.Join(
                edge_pb2.JoinRequest(
                    pair_id=pair_id,
                    role=role_to_proto(r),  # type: ignore[arg-type]
                    client_version="loadgen",
                )
            )
            for r in roles
        }
    except Exception as exc:  # noqa: BLE001 - counted and reported
        res.join_failures += 1
        res.stream_errors.append(f"join {pair_id}: {exc}")
        return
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
        for r in roles
    }
    # lock-step semantics (docs/EDGE.md): a downlink for slot s answers every frame of that role
    # with slot <= s, e.g. a late frame whose slot was already answered at the deadline
    outstanding: dict[str, dict[int, float]] = {r: {} for r in roles}
    answered_upto: dict[str, int] = dict.fromkeys(roles, -1)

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
                if slot > answered_upto[role]:
                    answered_upto[role] = slot
                now = time.perf_counter()
                for s in [s for s in out if s <= slot]:
                    t = out.pop(s)
                    res.frames_answered += 1
                    if s == slot:
                        res.rtt_s.append(now - t)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001
            res.stream_errors.append(f"{pair_id}/{role}: {type(exc).__name__}: {exc}")

    readers = [asyncio.create_task(reader(r)) for r in roles]
    n_slots = int(math.floor(spec.duration_s * spec.rate_hz))
    phase = 0.0 if spec.aligned else float(rng.uniform(0, 1.0 / spec.rate_hz))
    loop = asyncio.get_running_loop()
    offset = time.time() - loop.time()
    t0 = spec.start_at - offset + phase
    try:
        for slot in range(n_slots):
            due = t0 + slot / spec.rate_hz
            delay = due - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                res.send_lag_s.append(-delay)
            for r in roles:
                k = int(rng.integers(spec.k_min, spec.k_max + 1))
                frame = build_uplink_frame(
                    role=r,
                    slot=slot,
                    latent_z=pool[slot % len(pool), :k],
                    dtype=spec.dtype,
                    goal=(5.0, 0.1, -0.05) if r == "front" else None,
                    episode_seed=0,  # no episode: the proxy's channel for layout seed 0
                )
                if slot <= answered_upto[r]:
                    res.frames_answered += 1  # its slot was answered before it went out
                else:
                    outstanding[r][slot] = time.perf_counter()
                await calls[r].write(frame)
                res.frames_sent += 1
        t_drain = loop.time() + spec.drain_s
        while any(outstanding.values()) and loop.time() < t_drain:
            await asyncio.sleep(0.05)
        for r in roles:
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

    from ugvedge.v1 import edge_pb2_grpc

    res = LoadResult(pairs=len(spec.pair_ids))
    opts = [
        ("grpc.max_receive_message_length", spec.max_message_bytes),
        ("grpc.max_send_message_length", spec.max_message_bytes),
    ]
    channels: list[Any] = []
    tasks = []
    rng = np.random.default_rng(spec.seed)
    pool = rng.normal(size=(256, spec.k_max)).astype(np.float32)
    for i, pair_id in enumerate(spec.pair_ids):
        if i % spec.pairs_per_channel == 0:
            # distinct channel args so each gets its own HTTP/2 connection
            channels.append(
                grpc.aio.insecure_channel(
                    spec.target, options=[*opts, ("ugvedge.loadgen.channel", len(channels))]
                )
            )
        stub = edge_pb2_grpc.EdgeOffloadStub(channels[-1])
        sub = np.random.default_rng([spec.seed, i])
        tasks.append(asyncio.create_task(_drive_pair(stub, pair_id, spec, sub, pool, res)))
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
    res = asyncio.run(drive(spec))
    out.put(asdict(res))
