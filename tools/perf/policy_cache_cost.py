"""What the edge's three policy forwards cost per batch with warm and with cold caches.

Why: inside the serving edge a batch of 4 slots took ~2.5 ms of inference at 50 pairs
(`ugvedge_edge_inference_seconds` on /metrics), against ~0.3 ms in a tight loop. Between two
batches the loop touches plenty of other memory (gRPC, frames, Python objects), so the actors'
weights (~0.5 MB per policy, three of them, more than this machine's L2) come back from L3 or
memory each time. This script times pi1 + pi2 + pi3 on the shipped models in a tight loop
("warm") and after streaming a buffer of COLD_MB through the caches before every batch
("cold"), alternating twice.

Usage: .venv/bin/python tools/perf/policy_cache_cost.py [BATCH] [COLD_MB]
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from edge_service.loading import load_models
from ugvedge.config import load_settings


def main(batch: int, cold_mb: int) -> None:
    torch.set_num_threads(load_settings().edge.torch_threads)
    _codecs, policies = load_models(load_settings())
    rng = np.random.default_rng(0)
    s12 = rng.normal(size=(batch, 259)).astype(np.float32)
    s3 = rng.normal(size=(batch, 258)).astype(np.float32)
    flush = np.ones(cold_mb * 1024 * 1024 // 8)

    def per_batch_us(cold: bool, n: int = 200) -> float:
        total = 0.0
        for i in range(n + 20):
            if cold:
                flush.sum()
            t = time.perf_counter()
            policies.control(s12)
            policies.k(s3)
            if i >= 20:
                total += time.perf_counter() - t
        return 1e6 * total / n

    runs = [(name, per_batch_us(name == "cold")) for name in ("warm", "cold", "warm", "cold")]
    print(
        f"batch {batch}, pi1+pi2+pi3 per batch (us): " + ", ".join(f"{n} {v:.0f}" for n, v in runs)
    )


if __name__ == "__main__":
    main(
        int(sys.argv[1]) if len(sys.argv) > 1 else 4, int(sys.argv[2]) if len(sys.argv) > 2 else 64
    )
