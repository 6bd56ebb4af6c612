"""`ugvedge bench bits`: sizes of the raw scan, zstd, Draco, the latent and LSA frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from typer.testing import CliRunner

from simulator.lidar import Lidar
from ugv_client.encoder import OnboardEncoder
from ugvedge.artifacts import ArtifactStore
from ugvedge.codec import LsaCodec
from ugvedge.config import LidarPreset, load_settings
from ugvedge_cli.main import app


def _scans() -> list[np.ndarray]:
    """Small real scans: the project's LiDAR ray-cast in a floor + boxes scene, two poses."""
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
        return [lidar.scan([0, 0, 0.4], [0, 0, 0, 1]), lidar.scan([1, 0.5, 0.4], [0, 0, 0, 1])]
    finally:
        p.disconnect(cid)


def _models(tmp: Path, scans: list[np.ndarray]) -> Path:
    settings = load_settings()
    store = ArtifactStore(tmp)
    for role in ("front", "rear"):
        enc = OnboardEncoder.untrained(settings, role)
        enc.trained = True  # only sizes are measured here; the flag passes the loader's check
        store.register(f"encoder_{role}", enc.save(tmp / f"encoder_{role}.pt"), kind="encoder")
        lat = enc.encode_batch(scans)
        corpus = np.concatenate([lat, lat + 0.01 * np.arange(128)[None, :] / 128])
        codec = LsaCodec.fit(corpus)
        store.register(f"codec_lsa_{role}", codec.save(tmp / f"codec_lsa_{role}.npz"), kind="codec")
    return tmp


@pytest.mark.slow
def test_bench_bits_json(tmp_path: Path) -> None:
    scans = _scans()
    models = _models(tmp_path / "models", scans)
    scan_file = tmp_path / "scans.npz"
    np.savez(scan_file, front_0=scans[0], rear_0=scans[1])
    out = tmp_path / "bits.json"
    res = CliRunner().invoke(
        app,
        [
            "--set",
            f"paths.models_dir={models}",
            "bench",
            "bits",
            "--scans",
            str(scan_file),
            "--json",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "| method |" in res.output
    data = json.loads(out.read_text())
    rows = {r["method"]: r for r in data["rows"]}
    raw = rows["raw float32 (N x 3 x 32)"]
    assert raw["bits_front"] == len(scans[0]) * 96 and raw["ratio_vs_raw"] == 1.0
    assert rows["zstd level 19 (lossless)"]["bits_mean"] < raw["bits_mean"]
    d11, d14 = rows["Draco 11-bit quantization (lossy)"], rows["Draco 14-bit quantization (lossy)"]
    assert d11["bits_mean"] < d14["bits_mean"] < raw["bits_mean"]
    assert d14["max_point_error_m"] < d11["max_point_error_m"] < 0.05
    assert rows["latent x, 128 x float32"]["bits_front"] == 4096
    prev = 0.0
    for k in (1, 19, 22, 64, 127):
        payload = rows[f"LSA k={k} float32 payload (n_b*k)"]
        frame = rows[f"LSA k={k} float32 UplinkFrame"]
        assert payload["bits_front"] == 32 * k
        assert frame["bits_front"] > payload["bits_front"] and frame["bits_mean"] > prev
        assert frame["bits_front"] > frame["bits_rear"]  # the front's frames carry the goal
        prev = frame["bits_mean"]


def test_bench_bits_clear_errors(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["bench", "bits", "--scans", str(tmp_path / "none.npz")])
    assert res.exit_code == 2 and "recorded scans not found" in res.output
    scan_file = tmp_path / "scans.npz"
    np.savez(scan_file, front_0=np.ones((10, 3), np.float32))
    res = CliRunner().invoke(
        app,
        [
            "--set",
            f"paths.models_dir={tmp_path / 'empty'}",
            "bench",
            "bits",
            "--scans",
            str(scan_file),
        ],
    )
    assert res.exit_code == 2 and "train it with" in res.output
