"""Deterministic, point-order-independent scan preprocessing before the PointNet++ encoder.

Why: a 20,000-point scan is far more than the encoder needs and costs FPS/grouping time on the
UGV's CPU. A voxel grid keeps the geometry (one centroid per occupied voxel) and, computed as
below, is *exactly* independent of the order the LiDAR delivers its points in:

1. drop non-finite rows; keep points with ``range_min <= |p| <= range_max`` (and an optional
   z band) — a range crop in the robot frame;
2. quantize to integer millimetres (far below LiDAR noise) so that per-voxel sums are exact
   integers — float sums would depend on the summation order;
3. one centroid per occupied voxel (exact integer sum / count);
4. order the voxels by a bijective 64-bit mix (splitmix64) of their integer key: a canonical,
   content-defined order that is spatially "shuffled", so that "the first nsample points in a
   ball" (PointNet++ ball query) is an unbiased subset, and ties anywhere downstream (FPS argmax)
   break the same way whatever the input order was;
5. keep the first ``max_points`` of that order (a pseudo-random but purely geometric subset).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ugvedge.config import EncoderSettings

_QUANTUM_M = 1e-3  # integer millimetres
_KEY_BITS = 21  # per axis; key = three 21-bit fields (63 bits)
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


class ScanError(ValueError):
    """A scan the encoder cannot use (wrong shape or dtype, or nothing left after the crop)."""


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finalizer: a bijection on uint64, so distinct keys never tie."""
    z = x.astype(np.uint64, copy=True)
    z += np.uint64(0x9E3779B97F4A7C15)
    z ^= z >> np.uint64(30)
    z *= np.uint64(0xBF58476D1CE4E5B9)
    z ^= z >> np.uint64(27)
    z *= np.uint64(0x94D049BB133111EB)
    z ^= z >> np.uint64(31)
    return z


@dataclass(frozen=True)
class ScanPreprocessor:
    """Range crop + voxel-centroid downsampling + canonical order + cap (see module doc)."""

    range_min_m: float
    range_max_m: float
    z_min_m: float | None
    z_max_m: float | None
    voxel_size_m: float
    max_points: int

    def __post_init__(self) -> None:
        if not 0 <= self.range_min_m < self.range_max_m:
            raise ValueError(f"need 0 <= range_min_m < range_max_m, got {self.describe()}")
        if self.voxel_size_m < _QUANTUM_M:
            raise ValueError(f"voxel_size_m must be >= {_QUANTUM_M} m, got {self.voxel_size_m}")
        if self.range_max_m / self.voxel_size_m >= _KEY_OFFSET - 1:
            raise ValueError("range_max_m / voxel_size_m too large for the 21-bit voxel keys")
        if self.max_points < 1:
            raise ValueError(f"max_points must be >= 1, got {self.max_points}")
        if self.z_min_m is not None and self.z_max_m is not None and self.z_min_m >= self.z_max_m:
            raise ValueError(f"need z_min_m < z_max_m, got {self.z_min_m}, {self.z_max_m}")

    @classmethod
    def from_settings(cls, enc: EncoderSettings) -> ScanPreprocessor:
        return cls(
            range_min_m=enc.range_min_m,
            range_max_m=enc.range_max_m,
            z_min_m=enc.z_min_m,
            z_max_m=enc.z_max_m,
            voxel_size_m=enc.voxel_size_m,
            max_points=enc.max_points,
        )

    @property
    def voxel_quanta(self) -> int:
        """Voxel edge in whole millimetres (integer arithmetic keeps the grid exact)."""
        return max(1, round(self.voxel_size_m / _QUANTUM_M))

    def describe(self) -> dict[str, float | int | None]:
        """The parameters, for checkpoints and benchmark JSON."""
        return {
            "range_min_m": self.range_min_m,
            "range_max_m": self.range_max_m,
            "z_min_m": self.z_min_m,
            "z_max_m": self.z_max_m,
            "voxel_size_m": self.voxel_size_m,
            "max_points": self.max_points,
        }

    def __call__(self, scan: np.ndarray) -> np.ndarray:
        """(N, 3) robot-frame points -> (M, 3) float32 voxel centroids, M <= max_points."""
        pts = _check_scan(scan)
        pts = pts[np.isfinite(pts).all(axis=1)]
        r2 = np.einsum("ij,ij->i", pts, pts)
        keep = (r2 >= self.range_min_m**2) & (r2 <= self.range_max_m**2)
        if self.z_min_m is not None:
            keep &= pts[:, 2] >= self.z_min_m
        if self.z_max_m is not None:
            keep &= pts[:, 2] <= self.z_max_m
        pts = pts[keep]
        if len(pts) == 0:
            raise ScanError(
                f"no points left after the range crop [{self.range_min_m}, {self.range_max_m}] m"
                f" (input had {len(scan)} points)"
            )
        q = np.rint(pts.astype(np.float64) / _QUANTUM_M)  # integer-valued float64 (exact)
        vox = np.floor_divide(q.astype(np.int64), self.voxel_quanta) + _KEY_OFFSET
        key = (vox[:, 0] << (2 * _KEY_BITS)) | (vox[:, 1] << _KEY_BITS) | vox[:, 2]
        ukey, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        # Sums of integers below 2**53 are exact in float64, hence order-independent.
        cent = np.empty((len(ukey), 3), dtype=np.float64)
        for axis in range(3):
            cent[:, axis] = np.bincount(inverse, weights=q[:, axis], minlength=len(ukey))
        cent *= _QUANTUM_M / counts[:, None]
        order = np.argsort(_splitmix64(ukey.view(np.uint64)), kind="stable")
        return cent[order[: self.max_points]].astype(np.float32)


def _check_scan(scan: np.ndarray) -> np.ndarray:
    arr = np.asarray(scan)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ScanError(f"a scan must be an (N, 3) array of x, y, z; got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ScanError(f"a scan must be floating point; got dtype {arr.dtype}")
    return arr
