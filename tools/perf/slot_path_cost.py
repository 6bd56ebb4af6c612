"""The edge's own cost per pair slot, without gRPC: two frames checked, decoded and paired,
16-slot inference batches, downlinks built and marked written. A profiling aid for the slot
path (the shipped models, 200 pairs x 60 slots of synthetic frames); prints microseconds.

Usage: .venv/bin/python tools/perf/slot_path_cost.py
"""

# ruff: noqa: E402 - the project's imports come after configure_grpc_runtime() on purpose
from __future__ import annotations

import asyncio
import tempfile
import time

import numpy as np
import torch

from ugvedge.grpc_runtime import configure_grpc_runtime

configure_grpc_runtime()  # this script is a process entry point: before grpc loads

from edge_service.loading import load_models
from edge_service.metrics import EdgeMetrics
from edge_service.service import EdgeService
from edge_service.store import EdgeStore
from ugvedge.config import Settings
from ugvedge.frames import StreamBinding, build_uplink_frame, role_to_proto
from ugvedge.v1 import edge_pb2


async def main(npairs: int = 200, nslots: int = 60, batch: int = 16) -> None:
    torch.set_num_threads(1)
    s = Settings()
    codecs, policies = load_models(s)
    tmp = tempfile.mkdtemp()
    store = EdgeStore(f"{tmp}/x.sqlite3", bucket_s=s.edge.stats_bucket_s, flush_s=3600)
    svc = EdgeService(s, codecs=codecs, policies=policies, store=store, metrics=EdgeMetrics())
    await svc.start()
    await svc.batcher.stop()  # batches are run by hand below
    rng = np.random.default_rng(0)
    pool = rng.normal(size=(64, 127)).astype(np.float32)
    streams = []
    for i in range(npairs):
        pid = f"p{i:04d}"
        for r in ("front", "rear"):
            j = svc.join(edge_pb2.JoinRequest(pair_id=pid, role=role_to_proto(r)))
            ch = svc.open_stream()
            svc.bind_stream(ch, StreamBinding(
                token=j.session.token, pair_id=pid, role=r, codec_id=codecs[r].codec_id,
                codec_version=codecs[r].version, dtype="float32",
            ).metadata())  # fmt: skip
            streams.append((pid, r, j, ch))
    rows = []
    for slot in range(nslots):
        row = []
        for _pid, r, _j, ch in streams:
            k = int(rng.integers(1, 128))
            f = build_uplink_frame(
                role=r, slot=slot, latent_z=pool[slot % 64, :k], dtype="float32",
                goal=(5.0, 0.1, -0.05) if r == "front" else None,
            )  # fmt: skip
            row.append((ch, edge_pb2.UplinkFrame.FromString(f.SerializeToString())))
        rows.append(row)
    t_in = t_batch = t_out = 0.0
    n = 0
    for slot, row in enumerate(rows):
        for i in range(0, len(row), 2 * batch):
            t0 = time.perf_counter()
            for ch, f in row[i : i + 2 * batch]:
                svc.handle_frame(ch, f)
            t1 = time.perf_counter()
            jobs = svc.batcher._pending[:]
            svc.batcher._pending.clear()
            svc.batcher._process(jobs)  # inference + downlinks queued
            t2 = time.perf_counter()
            for ch, _f in row[i : i + 2 * batch]:
                while not ch.queue.empty():
                    item = ch.queue.get_nowait()
                    item.downlink.SerializeToString()
                    if item.on_written:
                        item.on_written()
            t3 = time.perf_counter()
            if slot >= 5:  # warm
                t_in += t1 - t0
                t_batch += t2 - t1
                t_out += t3 - t2
                n += len(jobs)
    us = 1e6 / n
    print(
        f"slots={n} per slot: 2 frames in {t_in * us:.1f} us, batch of {batch} (inference + "
        f"downlinks) {t_batch * us:.1f} us, written {t_out * us:.1f} us, "
        f"total {(t_in + t_batch + t_out) * us:.1f} us"
    )
    store.close()


if __name__ == "__main__":
    asyncio.run(main())
