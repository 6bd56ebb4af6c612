"""Compiled (numba) kernels of PointNet++'s two geometric steps: farthest point sampling and the
ball query.

Why: FPS is sequential (each pick depends on the last), so in PyTorch it is a Python loop of
~6 tensor ops per pick; at a few thousand points on one core that loop is dispatch-bound (about
14 ms for the encoder's 512 + 128 picks). Compiled, one pick is one pass over the points.

They compute exactly what ``ugv_client.pointnet``'s PyTorch loops compute, in the same float32
operations in the same order (dx*dx + dy*dy, then + dz*dz; a running minimum; the first maximal
index on ties), so indices and distances are bit-identical and a trained encoder's outputs do
not move (tests/ugv_client/test_pointnet.py holds both paths equal). No fastmath: without it LLVM
may not contract a*b + c into a fused multiply-add, which would change the rounding.

Compiled on first use and cached next to this file (``cache=True``), so a process pays the JIT
once per machine, not per start.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def fps_kernel(
    xyz: np.ndarray,  # (B, N, 3) float32, C-contiguous
    valid: np.ndarray,  # (B, N) bool
    start: np.ndarray,  # (B,) int64
    npoint: int,
    dist_out: np.ndarray,  # (B, npoint, N) float32, or (0, 0, 0) to skip
) -> np.ndarray:
    """Farthest point sampling; returns the (B, npoint) int64 picks and fills ``dist_out``
    with every pick's squared distances to all points when it has the full shape."""
    b_n, n, _ = xyz.shape
    want = dist_out.shape[0] == b_n
    idx = np.empty((b_n, npoint), dtype=np.int64)
    mind = np.empty(n, dtype=np.float32)
    inf = np.float32(np.inf)
    for b in range(b_n):
        for i in range(n):
            mind[i] = inf if valid[b, i] else np.float32(-1.0)
        far = start[b]
        for s in range(npoint):
            idx[b, s] = far
            cx = xyz[b, far, 0]
            cy = xyz[b, far, 1]
            cz = xyz[b, far, 2]
            best = -inf
            besti = 0
            for i in range(n):
                dx = xyz[b, i, 0] - cx
                dy = xyz[b, i, 1] - cy
                dz = xyz[b, i, 2] - cz
                d = dx * dx + dy * dy
                d = d + dz * dz
                if want:
                    dist_out[b, s, i] = d
                m = mind[i]
                if d < m:
                    m = d
                    mind[i] = m
                if m > best:
                    best = m
                    besti = i
            far = besti
    return idx


@njit(cache=True, nogil=True)
def ball_query_kernel(dist2: np.ndarray, radius2: float, nsample: int) -> np.ndarray:
    """(B, S, N) float32 squared distances -> (B, S, nsample) int64: per centre the first
    ``nsample`` indices in index order with d <= r^2, padded with the first; a centre with none
    inside falls back to its nearest point (first on ties)."""
    b_n, s_n, n = dist2.shape
    r2 = np.float32(radius2)
    out = np.empty((b_n, s_n, nsample), dtype=np.int64)
    for b in range(b_n):
        for s in range(s_n):
            count = 0
            for i in range(n):
                if dist2[b, s, i] <= r2:
                    out[b, s, count] = i
                    count += 1
                    if count == nsample:
                        break
            if count == 0:
                best = dist2[b, s, 0]
                besti = 0
                for i in range(1, n):
                    if dist2[b, s, i] < best:
                        best = dist2[b, s, i]
                        besti = i
                out[b, s, 0] = besti
                count = 1
            first = out[b, s, 0]
            for j in range(count, nsample):
                out[b, s, j] = first
    return out
