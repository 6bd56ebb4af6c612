"""`ugvedge bench encode` times a recorded (ray-cast) scan and fails clearly without one."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pybullet as p
from typer.testing import CliRunner

from simulator.lidar import Lidar
from ugvedge.config import LidarPreset
from ugvedge_cli.main import app

KEYS = {
    "points",
    "threads",
    "encode_ms_p50",
    "encode_ms_p95",
    "warmup",
    "repeats",
    "resampling",
    "preprocessing",
    "model_parameters",
    "scan_source",
}


def _record(path: Path) -> int:
    """A small real scan: the project's LiDAR ray-cast in a floor + boxes scene."""
    cid = p.connect(p.DIRECT)
    try:
        floor = p.createCollisionShape(p.GEOM_BOX, halfExtents=[10, 10, 0.05], physicsClientId=cid)
        p.createMultiBody(0, floor, basePosition=[0, 0, -0.05], physicsClientId=cid)
        for x, y in [(3, 0), (-2, 2), (0, -4)]:
            box = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.5, 1, 1], physicsClientId=cid)
            p.createMultiBody(0, box, basePosition=[x, y, 1], physicsClientId=cid)
        lidar = Lidar(
            cid,
            LidarPreset(channels=8, columns=256),
            vfov_deg=15.0,
            min_range_m=0.3,
            max_range_m=30.0,
        )
        scan = lidar.scan([0, 0, 0.4], [0, 0, 0, 1])
    finally:
        p.disconnect(cid)
    np.savez(path, front=scan, rear=scan[::-1].copy())
    return len(scan)


def test_bench_encode_json(tmp_path: Path) -> None:
    scans = tmp_path / "scans.npz"
    recorded = _record(scans)
    out = tmp_path / "encode.json"
    args = [
        "bench",
        "encode",
        "--scans",
        str(scans),
        "--points",
        "3000",
        "--threads",
        "1",
        "--warmup",
        "1",
        "--repeats",
        "3",
        "--json",
        str(out),
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data.keys() >= KEYS
    assert data["points"] == 3000 and data["threads"] == 1 and data["repeats"] == 3
    assert data["recorded_points"] == recorded
    assert data["resampling"].startswith("tiled" if recorded < 3000 else "subsampled")
    assert 0 < data["encode_ms_p50"] <= data["encode_ms_p95"]
    assert data["model_parameters"] > 0 and data["latent_dim"] == 128


def test_bench_encode_clear_errors(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["bench", "encode", "--scans", str(tmp_path / "none.npz")])
    assert res.exit_code == 2 and "recorded scans not found" in res.output
    bad = tmp_path / "bad.npz"
    np.savez(bad, other=np.zeros((5, 3), np.float32))
    res = CliRunner().invoke(app, ["bench", "encode", "--scans", str(bad)])
    assert res.exit_code == 2 and "no scan 'front_0'" in res.output
