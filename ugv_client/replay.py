"""Replay UGV pairs for load tests: real latent traces, real codec, closed-loop k, no physics.

A trace (``models/latent_traces.npz``, format ``ugvedge.latent_traces/1``) holds, for every slot
of real simulator rollouts, both UGVs' PointNet++ latents and the front's goal vector. A replay
pair does what the UGV clients do after their encoder: LSA-encode the slot's latent with the k
the edge last sent (``OnboardStack.frame``'s path: codec.encode + build_uplink_frame), send it on
its Control stream at ``rate_hz`` (open loop, as robots on a wall clock), and time each slot's
round trip (frame written -> the downlink answering it). Pairs start at different trace offsets
and random phases. Runs in worker processes spawned before any gRPC object exists.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

TRACE_FORMAT = "ugvedge.latent_traces/1"


class TraceError(ValueError):
    """A trace file that is missing or not of the expected format."""


@dataclass(frozen=True)
class LatentTrace:
    front: np.ndarray  # (T, d) float32
    rear: np.ndarray  # (T, d) float32
    goal: np.ndarray  # (T, 3) float32

    @classmethod
    def load(cls, path: str | Path) -> LatentTrace:
        p = Path(path)
        if not p.is_file():
            raise TraceError(f"latent trace not found: {p}")
        with np.load(p, allow_pickle=False) as z:
            if "format" not in z or str(z["format"]) != TRACE_FORMAT:
                raise TraceError(f"{p} is not a {TRACE_FORMAT} file")
            front, rear, goal = z["front"], z["rear"], z["goal"]
        if not (len(front) == len(rear) == len(goal) > 0) or goal.shape[1:] != (3,):
            raise TraceError(f"{p}: front/rear/goal lengths or shapes disagree")
        return cls(front.astype(np.float32), rear.astype(np.float32), goal.astype(np.float32))

    def __len__(self) -> int:
        return len(self.front)


@dataclass
class ReplaySpec:
    target: str
    pair_ids: list[str]
    rate_hz: float
    duration_s: float
    start_at: float  # wall clock (time.time()) of slot 0
    trace_path: str
    codec_paths: dict[str, str]  # role -> codec .npz (the edge's basis)
    seed: int = 0
    dtype: str = "float32"
    k_min: int = 1
    k_max: int = 127
    pairs_per_channel: int = 25
    drain_s: float = 1.5
    max_message_bytes: int = 4 * 1024 * 1024
    nice: int = 0


@dataclass
class ReplayResult:
    pairs: int = 0
    frames_sent: int = 0
    frames_answered: int = 0
    join_failures: int = 0
    stream_errors: list[str] = field(default_factory=list)
    rtt_s: list[float] = field(default_factory=list)
    send_lag_s: list[float] = field(default_factory=list)
    k_sum: dict[str, int] = field(default_factory=lambda: {"front": 0, "rear": 0})

    def merge(self, other: ReplayResult) -> None:
        self.pairs += other.pairs
        self.frames_sent += other.frames_sent
        self.frames_answered += other.frames_answered
        self.join_failures += other.join_failures
        self.stream_errors.extend(other.stream_errors[:20])
        self.rtt_s.extend(other.rtt_s)
        self.send_lag_s.extend(other.send_lag_s)
        for r in self.k_sum:
            self.k_sum[r] += other.k_sum.get(r, 0)


async def _replay_pair(
    stub: Any,
    pair_id: str,
    spec: ReplaySpec,
    trace: LatentTrace,
    codecs: dict[str, Any],
    rng: np.random.Generator,
    res: ReplayResult,
) -> None:
    import grpc

    from ugvedge import __version__
    from ugvedge.frames import StreamBinding, build_uplink_frame, role_to_proto
    from ugvedge.v1 import edge_pb2

    roles = ("front", "rear")
    try:
        joins = {
            r: await stub.Join(
                edge_pb2.JoinRequest(
                    pair_id=pair_id,
                    role=role_to_proto(r),  # type: ignore[arg-type]
                    client_version=f"replay/{__version__}",
                    encoder_version="trace",
                ),
                timeout=30,
            )
            for r in roles
        }
    except Exception as exc:  # noqa: BLE001 - counted and reported
        res.join_failures += 1
        res.stream_errors.append(f"join {pair_id}: {exc}")
        return
    for r in roles:
        if (joins[r].codec_id, joins[r].codec_version) != (codecs[r].codec_id, codecs[r].version):
            res.stream_errors.append(f"{pair_id}/{r}: edge codec {joins[r].codec_version} differs")
            res.join_failures += 1
            return
    k = {r: int(joins[r].initial_k) for r in roles}
    calls = {
        r: stub.Control(
            metadata=StreamBinding(
                token=joins[r].session_token,
                pair_id=pair_id,
                role=r,
                codec_id=codecs[r].codec_id,
                codec_version=codecs[r].version,
                dtype=spec.dtype,
            ).metadata()
        )
        for r in roles
    }
    sent_at: dict[tuple[str, int], float] = {}

    async def reader(role: str) -> None:
        try:
            while True:
                dl = await calls[role].read()
                if dl is grpc.aio.EOF:
                    return
                t = sent_at.pop((role, int(dl.slot)), None)
                if t is not None:
                    res.frames_answered += 1
                    res.rtt_s.append(time.perf_counter() - t)
                if spec.k_min <= dl.next_k <= spec.k_max:
                    k[role] = int(dl.next_k)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001
            res.stream_errors.append(f"{pair_id}/{role}: {type(exc).__name__}: {exc}")

    readers = [asyncio.create_task(reader(r)) for r in roles]
    n_slots = int(math.floor(spec.duration_s * spec.rate_hz))
    offset = int(rng.integers(0, len(trace)))
    loop = asyncio.get_running_loop()
    t0 = spec.start_at - (time.time() - loop.time()) + float(rng.uniform(0, 1.0 / spec.rate_hz))
    try:
        for slot in range(n_slots):
            delay = t0 + slot / spec.rate_hz - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                res.send_lag_s.append(-delay)
            i = (offset + slot) % len(trace)
            for r in roles:
                x = trace.front[i] if r == "front" else trace.rear[i]
                frame = build_uplink_frame(
                    role=r,
                    slot=slot,
                    latent_z=codecs[r].encode(x, k[r]),
                    dtype=spec.dtype,
                    goal=tuple(float(v) for v in trace.goal[i]) if r == "front" else None,
                    episode_seed=0,  # no episode: the proxy's channel for layout seed 0
                )
                sent_at[(r, slot)] = time.perf_counter()
                res.k_sum[r] += k[r]
                await calls[r].write(frame)
                res.frames_sent += 1
        await asyncio.sleep(spec.drain_s)
        for r in roles:
            await calls[r].done_writing()
    except Exception as exc:  # noqa: BLE001
        res.stream_errors.append(f"{pair_id}: {type(exc).__name__}: {exc}")
    finally:
        for t in readers:
            t.cancel()
        for c in calls.values():
            c.cancel()


async def replay(spec: ReplaySpec) -> ReplayResult:
    """Drive ``spec.pair_ids`` against ``spec.target`` (the proxy or the edge)."""
    import grpc

    from ugvedge.codec import load_codec
    from ugvedge.v1 import edge_pb2_grpc

    trace = LatentTrace.load(spec.trace_path)
    codecs = {r: load_codec(p) for r, p in spec.codec_paths.items()}
    res = ReplayResult(pairs=len(spec.pair_ids))
    opts = [
        ("grpc.max_receive_message_length", spec.max_message_bytes),
        ("grpc.max_send_message_length", spec.max_message_bytes),
    ]
    channels: list[Any] = []
    tasks = []
    for i, pair_id in enumerate(spec.pair_ids):
        if i % spec.pairs_per_channel == 0:
            channels.append(
                grpc.aio.insecure_channel(
                    spec.target, options=[*opts, ("ugvedge.replay.channel", len(channels))]
                )
            )
        stub = edge_pb2_grpc.EdgeOffloadStub(channels[-1])
        rng = np.random.default_rng([spec.seed, i])
        tasks.append(
            asyncio.create_task(_replay_pair(stub, pair_id, spec, trace, codecs, rng, res))
        )
    await asyncio.gather(*tasks)
    for ch in channels:
        await ch.close()
    return res


def run_worker(spec_dict: dict[str, Any], out: Any) -> None:
    """Process entry point: replay, put the result dict on ``out``."""
    spec = ReplaySpec(**spec_dict)
    if spec.nice:
        import os

        os.nice(spec.nice)
    out.put(asdict(asyncio.run(replay(spec))))
