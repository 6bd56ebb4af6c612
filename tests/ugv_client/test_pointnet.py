"""PointNet++ encoder: FPS and ball query against brute force, order invariance, batching.

Primitives are checked on small random clouds (any point set must work); the encoder is checked
on small scans ray-cast by the project's LiDAR in a tiny PyBullet scene.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as p
import pytest
import torch

from simulator.lidar import Lidar
from ugv_client.encoder import EncoderCheckpointError, OnboardEncoder
from ugv_client.pointnet import (
    PointNetConfig,
    PointNetEncoder,
    SALayerConfig,
    ball_query,
    ball_query_torch,
    farthest_point_sample,
    fold_batchnorm,
    fps_torch,
    pad_clouds,
    pairwise_sq_dist,
)
from ugv_client.scan_preprocess import ScanError, ScanPreprocessor
from ugvedge.config import LidarPreset, Settings

# ----------------------------------------------------------------------------- references


def fps_reference(pts: np.ndarray, npoint: int, start: int) -> list[int]:
    """Textbook FPS in float64: next = argmax over points of min distance to the picked set."""
    mind = np.full(len(pts), np.inf)
    picked = [start]
    for _ in range(npoint - 1):
        mind = np.minimum(mind, ((pts - pts[picked[-1]]) ** 2).sum(1))
        picked.append(int(np.argmax(mind)))
    return picked


def ball_reference(centres: np.ndarray, pts: np.ndarray, radius: float, k: int) -> np.ndarray:
    out = np.empty((len(centres), k), dtype=np.int64)
    for i, c in enumerate(centres):
        d2 = ((pts - c) ** 2).sum(1)
        inside = np.flatnonzero(d2 <= radius**2)[:k]
        if len(inside) == 0:
            inside = np.array([int(np.argmin(d2))])
        out[i] = np.concatenate([inside, np.full(k - len(inside), inside[0])])
    return out


# ----------------------------------------------------------------------------- primitives


@pytest.mark.parametrize("n,npoint", [(40, 10), (200, 32), (257, 64)])
def test_fps_matches_bruteforce(n: int, npoint: int) -> None:
    rng = np.random.default_rng(n)
    pts = rng.uniform(-5, 5, size=(3, n, 3)).astype(np.float32)
    starts = np.array([0, 7, n - 1])
    idx, dist = farthest_point_sample(
        torch.from_numpy(pts), npoint, start=torch.from_numpy(starts), return_distances=True
    )
    for b in range(3):
        assert idx[b].tolist() == fps_reference(pts[b].astype(np.float64), npoint, starts[b])
    # The distance matrix it returns is the squared distance of each pick to every point.
    centres = torch.from_numpy(pts)[torch.arange(3)[:, None], idx]
    assert dist is not None
    torch.testing.assert_close(dist, pairwise_sq_dist(centres, torch.from_numpy(pts)))


def test_fps_padding_is_never_picked_and_batch_equals_single() -> None:
    rng = np.random.default_rng(1)
    clouds = [torch.from_numpy(rng.normal(size=(m, 3)).astype(np.float32)) for m in (30, 55, 8)]
    xyz, valid = pad_clouds(clouds)
    assert valid is not None and xyz.shape == (3, 55, 3)
    starts = torch.tensor([3, 0, 5])
    idx, _ = farthest_point_sample(xyz, 16, valid=valid, start=starts)
    for b, cloud in enumerate(clouds):
        single, _ = farthest_point_sample(cloud[None], 16, start=starts[b : b + 1])
        assert torch.equal(idx[b], single[0])
        assert int(idx[b].max()) < len(cloud)  # padding never chosen
    # A cloud smaller than npoint: all 8 points first, then repeats of already-picked points.
    assert sorted(set(idx[2].tolist())) == list(range(8))
    assert sorted(idx[2, :8].tolist()) == list(range(8))


@pytest.mark.parametrize("radius,k", [(0.5, 4), (1.0, 16), (3.0, 8)])
def test_ball_query_matches_bruteforce(radius: float, k: int) -> None:
    rng = np.random.default_rng(int(radius * 10) + k)
    pts = rng.uniform(-3, 3, size=(2, 300, 3)).astype(np.float32)
    centres = pts[:, :20].copy()
    centres[1, 0] = (50.0, 50.0, 50.0)  # an empty ball: falls back to the nearest point
    d2 = pairwise_sq_dist(torch.from_numpy(centres), torch.from_numpy(pts))
    got = ball_query(d2, radius, k)
    for b in range(2):
        ref = ball_reference(centres[b].astype(np.float64), pts[b].astype(np.float64), radius, k)
        np.testing.assert_array_equal(got[b].numpy(), ref)


def test_ball_query_ignores_masked_points() -> None:
    pts = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [5.0, 0, 0]]])
    d2 = pairwise_sq_dist(pts[:, :1], pts)
    d2[..., 1] = float("inf")  # as SetAbstraction masks padding
    assert ball_query(d2, 0.5, 4).tolist() == [[[0, 2, 0, 0]]]


def test_compiled_kernels_equal_the_torch_loops_bit_for_bit() -> None:
    """The numba FPS and ball query give exactly the PyTorch loops' picks, distances and balls
    (same float32 operations in the same order), with padding, starts and ties."""
    rng = np.random.default_rng(7)
    clouds = [torch.from_numpy(rng.normal(size=(m, 3)).astype(np.float32) * 4) for m in (900, 57)]
    clouds.append(torch.from_numpy(np.round(rng.normal(size=(300, 3)), 1).astype(np.float32)))
    xyz, valid = pad_clouds(clouds)  # rounded cloud: many equal distances (ties)
    starts = torch.tensor([5, 0, 299])
    for npoint in (1, 64, 400):
        got_i, got_d = farthest_point_sample(
            xyz, npoint, valid=valid, start=starts, return_distances=True
        )
        ref_i, ref_d = fps_torch(xyz, npoint, valid=valid, start=starts, return_distances=True)
        assert torch.equal(got_i, ref_i)
        assert got_d is not None and ref_d is not None
        assert torch.equal(got_d, ref_d)
        d2 = ref_d.masked_fill(~valid.unsqueeze(1), float("inf"))
        for radius, k in ((0.3, 8), (1.0, 32), (50.0, 16)):
            assert torch.equal(ball_query(d2, radius, k), ball_query_torch(d2, radius, k))
    far = torch.full((1, 2, 5), float("inf"))  # no point in any ball: nearest (first) fallback
    far[0, 1, 3] = 9.0
    assert torch.equal(ball_query(far, 0.5, 3), ball_query_torch(far, 0.5, 3))


def test_encoder_outputs_do_not_depend_on_the_kernels(
    scans: list[np.ndarray], monkeypatch: pytest.MonkeyPatch
) -> None:
    import ugv_client.pointnet as pn

    enc = OnboardEncoder.untrained(Settings(), "front")
    fast = enc.encode_batch(scans)
    monkeypatch.setattr(pn, "KERNELS_ENABLED", False)
    assert np.array_equal(enc.encode_batch(scans), fast)


# ----------------------------------------------------------------------------- preprocessing


def _pre(**kw: float) -> ScanPreprocessor:
    args = dict(
        range_min_m=0.3,
        range_max_m=20.0,
        z_min_m=None,
        z_max_m=None,
        voxel_size_m=0.2,
        max_points=4096,
    )
    args.update(kw)
    return ScanPreprocessor(**args)  # type: ignore[arg-type]


def test_preprocess_voxel_centroids_crop_and_order_invariance() -> None:
    rng = np.random.default_rng(3)
    scan = rng.uniform(-25, 25, size=(3000, 3)).astype(np.float32)
    scan[:5] = np.nan  # non-finite rows are dropped
    pre = _pre(voxel_size_m=2.0)
    out = pre(scan)
    # Brute-force: the mean of every occupied 2 m voxel among the cropped points.
    pts = scan[np.isfinite(scan).all(1)].astype(np.float64)
    r = np.linalg.norm(pts, axis=1)
    pts = pts[(r >= 0.3) & (r <= 20.0)]
    keys = np.floor(np.rint(pts * 1000) / 2000).astype(np.int64)
    ukeys, inv = np.unique(keys, axis=0, return_inverse=True)
    ref = np.stack([pts[inv == g].mean(0) for g in range(len(ukeys))])
    assert out.dtype == np.float32 and out.shape == ref.shape
    # A centroid lies inside its voxel: match output rows to voxels by that key.
    out_keys = np.floor(out.astype(np.float64) / 2.0).astype(np.int64)
    order = np.lexsort(out_keys.T[::-1])
    np.testing.assert_array_equal(out_keys[order], ukeys)
    np.testing.assert_allclose(out[order], ref, atol=1e-3)
    # Exactly independent of the input order.
    perm = rng.permutation(len(scan))
    assert np.array_equal(pre(scan[perm]), out)


def test_preprocess_cap_z_band_and_errors() -> None:
    rng = np.random.default_rng(4)
    scan = rng.uniform(-10, 10, size=(5000, 3)).astype(np.float32)
    capped = _pre(max_points=100)(scan)
    assert capped.shape == (100, 3)
    assert np.array_equal(capped, _pre(max_points=100)(scan[::-1].copy()))
    banded = _pre(z_min_m=-1.0, z_max_m=1.0)(scan)
    assert banded[:, 2].min() >= -1.0 and banded[:, 2].max() <= 1.0
    with pytest.raises(ScanError, match=r"\(N, 3\)"):
        _pre()(np.zeros((10, 2), np.float32))
    with pytest.raises(ScanError, match="floating"):
        _pre()(np.zeros((10, 3), np.int32))
    with pytest.raises(ScanError, match="no points left"):
        _pre()(np.full((10, 3), 100.0, np.float32))
    with pytest.raises(ValueError):
        _pre(range_min_m=5.0, range_max_m=1.0)


# ----------------------------------------------------------------------------- encoder


@pytest.fixture(scope="module")
def scans() -> list[np.ndarray]:
    """Two real ray-cast scans (different poses, different sizes) of a small box scene."""
    cid = p.connect(p.DIRECT)
    try:
        floor = p.createCollisionShape(p.GEOM_BOX, halfExtents=[10, 10, 0.05], physicsClientId=cid)
        p.createMultiBody(0, floor, basePosition=[0, 0, -0.05], physicsClientId=cid)
        for x, y, hx, hy, hz in [
            (3, 0, 0.3, 2, 1),
            (-2, 2, 1, 0.3, 0.5),
            (0, -4, 3, 0.2, 1.5),
            (1.2, 1.5, 0.3, 0.2, 0.15),
            (-4, -1, 0.5, 0.5, 2),
        ]:
            shape = p.createCollisionShape(
                p.GEOM_BOX, halfExtents=[hx, hy, hz], physicsClientId=cid
            )
            p.createMultiBody(0, shape, basePosition=[x, y, hz], physicsClientId=cid)
        lidar = Lidar(
            cid,
            LidarPreset(channels=8, columns=256),
            vfov_deg=15.0,
            min_range_m=0.3,
            max_range_m=30.0,
        )
        out = [
            lidar.scan([0, 0, 0.4], [0, 0, 0, 1]),
            lidar.scan([0.5, -1.0, 0.4], p.getQuaternionFromEuler([0, 0, 0.7])),
        ]
    finally:
        p.disconnect(cid)
    assert len(out[0]) != len(out[1]) and min(len(o) for o in out) > 500
    return out


def small_settings() -> Settings:
    return Settings.model_validate(
        {
            "encoder": {
                "voxel_size_m": 0.1,
                "sa_layers": [
                    {"npoint": 64, "radius_m": 0.8, "nsample": 16, "mlp": [16, 32]},
                    {"npoint": 16, "radius_m": 2.5, "nsample": 8, "mlp": [32, 32]},
                ],
                "global_mlp": [64],
                "head_hidden": [64],
            }
        }
    )


def test_encode_shape_range_and_determinism(scans: list[np.ndarray]) -> None:
    enc = OnboardEncoder.untrained(small_settings(), "front")
    x = enc.encode(scans[0])
    assert x.shape == (128,) and x.dtype == np.float32
    assert np.all((x >= 0) & (x <= 1)) and np.all(np.isfinite(x))
    assert np.array_equal(x, enc.encode(scans[0]))
    assert np.array_equal(x, OnboardEncoder.untrained(small_settings(), "front").encode(scans[0]))
    assert not enc.trained
    # theta_e1 and theta_e2 are separate networks (different init).
    rear = OnboardEncoder.untrained(small_settings(), "rear")
    assert rear.role == "rear" and not np.array_equal(x, rear.encode(scans[0]))


def test_encoder_is_invariant_to_point_order(scans: list[np.ndarray]) -> None:
    enc = OnboardEncoder.untrained(small_settings(), "rear")
    rng = np.random.default_rng(5)
    for scan in scans:
        x = enc.encode(scan)
        for _ in range(3):
            assert np.array_equal(enc.encode(scan[rng.permutation(len(scan))]), x)


def test_batched_equals_one_by_one(scans: list[np.ndarray]) -> None:
    enc = OnboardEncoder.untrained(small_settings(), "front")
    batch = enc.encode_batch([scans[0], scans[1], scans[0][::2].copy()])
    assert batch.shape == (3, 128)
    for row, scan in zip(batch, [scans[0], scans[1], scans[0][::2].copy()], strict=True):
        np.testing.assert_allclose(row, enc.encode(scan), rtol=0, atol=1e-6)


def test_default_architecture_on_a_full_scan(scans: list[np.ndarray]) -> None:
    enc = OnboardEncoder.untrained(Settings(), "front")
    big = np.concatenate([scans[0], scans[1]])  # more points than the first FPS keeps
    x = enc.encode(big)
    assert x.shape == (128,) and np.all((x >= 0) & (x <= 1))
    assert enc.model.parameter_count() < 500_000


def test_fold_batchnorm_matches_eval_model() -> None:
    cfg = PointNetConfig(
        sa_layers=(SALayerConfig(32, 1.0, 8, (16, 16)), SALayerConfig(8, 3.0, 8, (16, 32))),
        global_mlp=(32,),
        head_hidden=(32,),
        coord_scale_m=10.0,
        latent_dim=128,
    )
    torch.manual_seed(0)
    model = PointNetEncoder(cfg, "front")
    for m in model.modules():  # non-trivial BatchNorm statistics and affines
        if isinstance(m, torch.nn.BatchNorm1d):
            assert m.running_mean is not None and m.running_var is not None
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.5, 0.5)
    model.eval()
    xyz = torch.from_numpy(np.random.default_rng(6).uniform(-5, 5, (2, 200, 3)).astype(np.float32))
    with torch.inference_mode():
        torch.testing.assert_close(fold_batchnorm(model)(xyz), model(xyz), atol=1e-5, rtol=0)


def test_checkpoint_roundtrip_and_clear_errors(scans: list[np.ndarray], tmp_path: Path) -> None:
    enc = OnboardEncoder.untrained(small_settings(), "front")
    path = enc.save(tmp_path / "front.pt", meta={"note": "test"})
    back = OnboardEncoder.load(path, role="front")
    assert np.array_equal(back.encode(scans[1]), enc.encode(scans[1]))
    assert back.meta["note"] == "test" and back.preprocessor == enc.preprocessor
    with pytest.raises(EncoderCheckpointError, match="'front' encoder"):
        OnboardEncoder.load(path, role="rear")
    with pytest.raises(EncoderCheckpointError, match="not found"):
        OnboardEncoder.load(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(EncoderCheckpointError, match="cannot read"):
        OnboardEncoder.load(bad)


def test_empty_scan_is_a_clear_error() -> None:
    enc = OnboardEncoder.untrained(small_settings(), "front")
    with pytest.raises(ScanError, match="no points left"):
        enc.encode(np.zeros((0, 3), np.float32))
