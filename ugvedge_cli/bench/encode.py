"""`ugvedge bench encode`: on-board PointNet++ encode time of one real LiDAR scan.

The scan is a recorded simulator scan (``models/sample_scans.npz``, written by
``scripts/record_scans.py``), never random points. When ``--points`` differs from the recorded
size the scan is resampled deterministically (subsampled without replacement, or tiled with
exact duplicates) and the JSON says so. The timed call is the whole on-board path:
``OnboardEncoder.encode`` = preprocessing (crop, voxel grid, order, cap) + network, numpy in
and out, under ``torch.inference_mode``.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from ugvedge.config import ROLES
from ugvedge.stats import quantiles
from ugvedge_cli.bench import app
from ugvedge_cli.common import fail, settings_from, write_json

SAMPLE_SCANS = "sample_scans.npz"
RESAMPLE_SEED = 0


def load_recorded_scan(path: Path, role: str, key: str | None) -> tuple[np.ndarray, str]:
    """The (N, 3) scan stored under ``key`` in a recorded .npz (default: the role's name, or
    ``{role}_0``, the first scan of that role that scripts/record_scans.py writes)."""
    if not path.is_file():
        fail(
            f"recorded scans not found: {path} (record real simulator scans with "
            "`.venv/bin/python scripts/record_scans.py`, or pass --scans PATH)"
        )
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = list(data.keys())
            name = key or (role if role in keys else f"{role}_0")
            if name not in keys:
                fail(f"{path} has no scan {name!r} (it holds {keys}); choose one with --scan-key")
            scan = np.asarray(data[name])
    except (OSError, ValueError) as exc:
        fail(f"cannot read recorded scans {path}: {exc}")
    if scan.ndim != 2 or scan.shape[1] != 3 or len(scan) == 0:
        fail(f"{path}[{name!r}] must be a non-empty (N, 3) point array, got {scan.shape}")
    return scan.astype(np.float32, copy=False), name


def resample(scan: np.ndarray, points: int) -> tuple[np.ndarray, str]:
    """Deterministically bring a scan to ``points`` rows; returns the scan and what was done."""
    n = len(scan)
    if points == n:
        return scan, "none (recorded size)"
    if points < n:
        rng = np.random.default_rng(RESAMPLE_SEED)
        keep = np.sort(rng.choice(n, size=points, replace=False))  # keeps the ray order
        return scan[keep], f"subsampled {n} -> {points} without replacement (seed {RESAMPLE_SEED})"
    idx = np.arange(points) % n
    return scan[idx], (
        f"tiled {n} -> {points}: the recorded scan then its first {points - n} points again "
        "(exact duplicates; the voxel grid merges them, so only preprocessing sees the extra)"
    )


def _percentiles_ms(samples_ns: np.ndarray) -> dict[str, float | None]:
    return quantiles(samples_ns, (0.5, 0.95, 0.99), scale=1e-6)  # ns -> ms


def _time(fn: Any, warmup: int, repeats: int) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(repeats, dtype=np.float64)
    clock = time.perf_counter_ns
    for i in range(repeats):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@app.command("encode")
def bench_encode(
    ctx: typer.Context,
    points: Annotated[int, typer.Option("--points", min=1, help="scan size to time")] = 20_000,
    threads: Annotated[
        int | None, typer.Option("--threads", min=1, help="torch threads (default: settings)")
    ] = None,
    json_path: Annotated[
        str | None, typer.Option("--json", help="write the result JSON here ('-' = stdout)")
    ] = None,
    scans_path: Annotated[
        Path | None,
        typer.Option("--scans", help=f"recorded scans .npz (default: <models_dir>/{SAMPLE_SCANS})"),
    ] = None,
    role: Annotated[str, typer.Option("--role", help="front or rear")] = "front",
    scan_key: Annotated[
        str | None, typer.Option("--scan-key", help="array in --scans (default: the role)")
    ] = None,
    weights: Annotated[
        Path | None,
        typer.Option(
            "--weights",
            help="encoder checkpoint (default: a seeded untrained network;"
            " the time does not depend on the weights)",
        ),
    ] = None,
    warmup: Annotated[int, typer.Option("--warmup", min=0)] = 10,
    repeats: Annotated[int, typer.Option("--repeats", min=1)] = 100,
) -> None:
    """Time the on-board encoder (preprocess + PointNet++) on one real scan, one process."""
    settings = settings_from(ctx)
    if role not in ROLES:
        fail(f"--role must be one of {ROLES}, got {role!r}")
    n_threads = threads or settings.encoder.torch_threads
    import torch  # heavy: imported when the benchmark runs, not when the CLI starts

    from ugv_client.encoder import EncoderCheckpointError, OnboardEncoder
    from ugv_client.scan_preprocess import ScanError

    torch.set_num_threads(n_threads)
    path = scans_path or settings.paths.models_dir / SAMPLE_SCANS
    recorded, key = load_recorded_scan(path, role, scan_key)
    scan, resampling = resample(recorded, points)
    try:
        if weights is not None:
            encoder = OnboardEncoder.load(weights, role=role)
        else:
            encoder = OnboardEncoder.untrained(settings, role)
        cloud = encoder.preprocess(scan)
        latent = encoder.encode(scan)
    except (EncoderCheckpointError, ScanError) as exc:
        fail(str(exc))
    load_before = os.getloadavg()
    total = _time(lambda: encoder.encode(scan), warmup, repeats)
    pre = _time(lambda: encoder.preprocess(scan), min(warmup, 3), repeats)
    clouds = [torch.from_numpy(cloud)]
    net = _time(lambda: encoder.encode_clouds(clouds), min(warmup, 3), repeats)
    load_after = os.getloadavg()
    t, p, n = _percentiles_ms(total), _percentiles_ms(pre), _percentiles_ms(net)
    result: dict[str, Any] = {
        "points": int(len(scan)),
        "threads": n_threads,
        "encode_ms_p50": t["p50"],
        "encode_ms_p95": t["p95"],
        "encode_ms_p99": t["p99"],
        "target_ms_p50": 50.0,
        "meets_target": t["p50"] <= 50.0,
        "warmup": warmup,
        "repeats": repeats,
        "preprocess_ms_p50": p["p50"],
        "network_ms_p50": n["p50"],
        "scan_source": f"{path}[{key}]",
        "recorded_points": int(len(recorded)),
        "resampling": resampling,
        "role": role,
        "points_after_preprocessing": int(len(cloud)),
        "preprocessing": encoder.preprocessor.describe(),
        "architecture": encoder.model.cfg.to_dict(),
        "model_parameters": encoder.model.parameter_count(),
        "weights": str(weights) if weights is not None else "untrained (seeded init)",
        "latent_dim": int(latent.shape[0]),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "loadavg_1m_before_after": [round(load_before[0], 2), round(load_after[0], 2)],
        "torch": torch.__version__,
    }
    write_json(result, json_path)
    if json_path != "-":
        typer.echo(
            f"encode {len(scan)} points, {n_threads} thread(s): p50 {t['p50']} ms, "
            f"p95 {t['p95']} ms (preprocess {p['p50']} ms, network {n['p50']} ms; "
            f"{len(cloud)} voxels; load {load_before[0]:.2f}->{load_after[0]:.2f})"
        )
