"""PointNet++ (single-scale grouping) set-abstraction encoder in pure PyTorch, CPU-fast.

Stage 1 of the two-stage compression (DESIGN.md section 5, paper eqs. feature extractor +
static compressor): f_e (set abstraction layers) then f_s (FC head) -> x in [0, 1]^128.
One instance per UGV role (the paper's theta_e1 / theta_e2).

Speed notes (one core, ~4k voxelized points): FPS writes every centre's squared distances to
all points into a (S, N) matrix as it goes, so the ball query needs no second distance
computation (and no ``|a|^2 - 2ab + |b|^2`` cancellation). Both run as compiled kernels
(``ugv_client.sampling_kernels``, numba) on float32 CPU tensors, bit-identical to the PyTorch
loops kept here (``fps_torch``, ``ball_query_torch``: other dtypes, and the reference the tests
hold the kernels to): the PyTorch FPS loop is vectorized over the batch but dispatch-bound, the
PyTorch ball query turns ``dist <= r^2`` into "first ``nsample`` in index order" with one
``nonzero`` instead of a sort or top-k; the first layer of each MLP is split into a part on the
grouped relative coordinates and a part on the input features, the latter applied to the N
input points *before* gathering (the same linear map, on far fewer rows).

Inputs must be in a canonical order for exact order invariance: ``ScanPreprocessor`` gives one
(voxels ordered by a hash of their integer key). The FPS start is the valid point farthest from
the sensor origin (first such in that order), so the whole pipeline is a function of the point
*set*. Padded batches carry a ``valid`` mask; padding never becomes a centre or a neighbour, so
a batch gives the same latents as its clouds one by one.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from ugv_client import sampling_kernels
from ugvedge.config import EncoderSettings

_INF = float("inf")
# The compiled FPS / ball-query kernels (False: the PyTorch loops everywhere, for comparison).
KERNELS_ENABLED = True


# ----------------------------------------------------------------------------- primitives


def farthest_point_sample(
    xyz: torch.Tensor,
    npoint: int,
    *,
    valid: torch.Tensor | None = None,
    start: torch.Tensor | None = None,
    return_distances: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Iterative farthest point sampling, batched (see ``fps_torch`` for the contract): the
    compiled kernel for float32 CPU input, else the PyTorch loop. Indices and distances carry
    no gradient (they are geometry, not learned)."""
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz must be (B, N, 3), got {tuple(xyz.shape)}")
    b, n, _ = xyz.shape
    if n == 0 or npoint < 1:
        raise ValueError(f"need N >= 1 points and npoint >= 1, got N={n}, npoint={npoint}")
    if not _use_kernels(xyz):
        return fps_torch(xyz, npoint, valid=valid, start=start, return_distances=return_distances)
    x = xyz.detach().contiguous().numpy()
    v = np.ones((b, n), dtype=np.bool_) if valid is None else valid.contiguous().numpy()
    st = np.zeros(b, np.int64) if start is None else start.to(torch.long).reshape(b).numpy()
    dist = np.empty((b, npoint, n) if return_distances else (0, 0, 0), dtype=np.float32)
    idx = sampling_kernels.fps_kernel(x, v, np.ascontiguousarray(st), int(npoint), dist)
    return torch.from_numpy(idx), (torch.from_numpy(dist) if return_distances else None)


def _use_kernels(t: torch.Tensor) -> bool:
    return KERNELS_ENABLED and t.dtype == torch.float32 and t.device.type == "cpu"


def fps_torch(
    xyz: torch.Tensor,
    npoint: int,
    *,
    valid: torch.Tensor | None = None,
    start: torch.Tensor | None = None,
    return_distances: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Iterative farthest point sampling, batched, in PyTorch.

    xyz (B, N, 3); valid (B, N) bool (False = padding, never picked while a valid point is left
    unpicked); start (B,) long, index of the first pick (default 0). Returns indices (B, npoint)
    and, if asked, the squared distances (B, npoint, N) from every pick to every point (padding
    columns included as computed: mask them before use). Ties go to the lowest index. When a
    cloud has fewer than ``npoint`` valid points the remaining picks repeat index of the first
    point at distance 0 (i.e. already-picked points), as in the reference implementation.
    """
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"xyz must be (B, N, 3), got {tuple(xyz.shape)}")
    b, n, _ = xyz.shape
    if n == 0 or npoint < 1:
        raise ValueError(f"need N >= 1 points and npoint >= 1, got N={n}, npoint={npoint}")
    xt = xyz.transpose(1, 2).contiguous()  # (B, 3, N): contiguous rows per coordinate
    mind = xyz.new_full((b, n), _INF)
    if valid is not None:
        mind.masked_fill_(~valid, -1.0)
    far = (
        torch.zeros(b, dtype=torch.long) if start is None else start.to(torch.long).reshape(b)
    ).view(b, 1, 1)
    picks: list[torch.Tensor] = []
    dist = xyz.new_empty(npoint, b, n) if return_distances else None
    rows = dist.unbind(0) if dist is not None else (xyz.new_empty(b, n),) * npoint
    diff = xyz.new_empty(b, 3, n)
    dx, dy, dz = diff[:, 0], diff[:, 1], diff[:, 2]
    # Few, allocation-free ops per iteration: at ~4k points the loop is dispatch-bound.
    # (max(dim) returns the first maximal index, documented, and is faster than argmax.)
    for d in rows:
        picks.append(far)
        torch.sub(xt, xt.gather(2, far.expand(b, 3, 1)), out=diff)
        diff.mul_(diff)
        torch.add(dx, dy, out=d)
        d.add_(dz)
        torch.minimum(mind, d, out=mind)
        far = mind.max(dim=1).indices.view(b, 1, 1)
    idx = torch.cat(picks, dim=1).view(b, npoint)
    return idx, (dist.transpose(0, 1) if dist is not None else None)


def pairwise_sq_dist(centres: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(B, S, 3), (B, N, 3) -> (B, S, N) squared distances by direct differences (exact-ish)."""
    return (centres.unsqueeze(2) - points.unsqueeze(1)).square().sum(-1)


def ball_query(dist2: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    """PointNet++ ball query (see ``ball_query_torch`` for the contract): the compiled kernel
    for float32 CPU input, else the PyTorch version."""
    if not _use_kernels(dist2) or dist2.dim() != 3:
        return ball_query_torch(dist2, radius, nsample)
    d = dist2.detach().contiguous().numpy()
    return torch.from_numpy(
        sampling_kernels.ball_query_kernel(d, float(radius * radius), int(nsample))
    )


def ball_query_torch(dist2: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    """PointNet++ ball query on precomputed squared distances (B, S, N) -> (B, S, nsample).

    For every centre: the first ``nsample`` point indices, in index order, with
    ``dist2 <= radius**2``; a ball holding fewer is padded with its first index (so max-pooling
    is unaffected). A centre with no point in the ball (impossible when centres are points of the
    cloud) falls back to its nearest point. Mask padding by setting its distances to +inf.
    """
    b, s, n = dist2.shape
    inside = (dist2 <= radius * radius).reshape(b * s, n)
    nz = inside.nonzero()
    rows, cols = nz[:, 0], nz[:, 1]
    counts = torch.bincount(rows, minlength=b * s)
    first = torch.cumsum(counts, 0) - counts
    rank = torch.arange(rows.numel()) - first[rows]
    keep = rank < nsample
    out = torch.full((b * s, nsample), -1, dtype=torch.long)
    out[rows[keep], rank[keep]] = cols[keep]
    empty = counts == 0
    if bool(empty.any()):
        out[empty, 0] = dist2.reshape(b * s, n)[empty].argmin(dim=1)
    out = torch.where(out < 0, out[:, :1], out)
    return out.view(b, s, nsample)


def index_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather per batch: points (B, N, C), idx (B, *I) long -> (B, *I, C)."""
    b, n, c = points.shape
    flat = idx.reshape(b, -1)
    offset = (torch.arange(b) * n).view(b, 1)
    out = points.reshape(b * n, c).index_select(0, (flat + offset).reshape(-1))
    return out.view(*idx.shape, c)


# ----------------------------------------------------------------------------- modules


@dataclass(frozen=True)
class SALayerConfig:
    """One set-abstraction layer (mirrors ``ugvedge.config.SetAbstractionSpec``)."""

    npoint: int
    radius_m: float
    nsample: int
    mlp: tuple[int, ...]


@dataclass(frozen=True)
class PointNetConfig:
    """Architecture of a ``PointNetEncoder``; stored in checkpoints."""

    sa_layers: tuple[SALayerConfig, ...]
    global_mlp: tuple[int, ...]
    head_hidden: tuple[int, ...]
    coord_scale_m: float
    latent_dim: int

    @classmethod
    def from_settings(cls, enc: EncoderSettings, latent_dim: int) -> PointNetConfig:
        return cls(
            sa_layers=tuple(
                SALayerConfig(s.npoint, s.radius_m, s.nsample, tuple(s.mlp)) for s in enc.sa_layers
            ),
            global_mlp=tuple(enc.global_mlp),
            head_hidden=tuple(enc.head_hidden),
            coord_scale_m=enc.coord_scale_m,
            latent_dim=latent_dim,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PointNetConfig:
        return cls(
            sa_layers=tuple(
                SALayerConfig(
                    int(s["npoint"]),
                    float(s["radius_m"]),
                    int(s["nsample"]),
                    tuple(int(c) for c in s["mlp"]),
                )
                for s in d["sa_layers"]
            ),
            global_mlp=tuple(int(c) for c in d["global_mlp"]),
            head_hidden=tuple(int(c) for c in d["head_hidden"]),
            coord_scale_m=float(d["coord_scale_m"]),
            latent_dim=int(d["latent_dim"]),
        )


class _LinearBNReLU(nn.Module):
    """Shared per-point layer: Linear -> BatchNorm over all leading dims -> ReLU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=False)
        self.bn = nn.BatchNorm1d(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu_(_bn_last(self.bn, self.linear(x)))


def _bn_last(bn: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """BatchNorm1d over the last dim of an (..., C) tensor (Identity once folded)."""
    if isinstance(bn, nn.Identity):
        return x
    shape = x.shape
    return bn(x.reshape(-1, shape[-1])).view(shape)


class SetAbstraction(nn.Module):
    """FPS -> ball query -> group (relative xyz / radius [+ features]) -> shared MLP -> max."""

    def __init__(self, cfg: SALayerConfig, in_channels: int) -> None:
        super().__init__()
        self.cfg = cfg
        width = cfg.mlp[0]
        # First layer split: W [rel; f] = W_xyz rel + W_f f, with W_f f computed per input point.
        self.first_xyz = nn.Linear(3, width, bias=False)
        self.first_feat = nn.Linear(in_channels, width, bias=False) if in_channels else None
        self.first_bn = nn.BatchNorm1d(width)
        self.rest = nn.ModuleList(
            _LinearBNReLU(a, b) for a, b in zip(cfg.mlp[:-1], cfg.mlp[1:], strict=True)
        )

    @property
    def out_channels(self) -> int:
        return self.cfg.mlp[-1]

    def forward(
        self,
        xyz: torch.Tensor,
        feats: torch.Tensor | None,
        valid: torch.Tensor | None,
        start: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3) metres, feats (B, N, C) or None -> centres (B, S, 3), feats (B, S, C')."""
        cfg = self.cfg
        idx, dist2 = farthest_point_sample(
            xyz, cfg.npoint, valid=valid, start=start, return_distances=True
        )
        assert dist2 is not None
        if valid is not None:
            dist2 = dist2.masked_fill(~valid.unsqueeze(1), _INF)
        group = ball_query(dist2, cfg.radius_m, cfg.nsample)  # (B, S, K)
        centres = index_points(xyz, idx)  # (B, S, 3)
        rel = (index_points(xyz, group) - centres.unsqueeze(2)) * (1.0 / cfg.radius_m)
        h = self.first_xyz(rel)
        if self.first_feat is not None:
            if feats is None:
                raise ValueError("this set-abstraction layer expects input features")
            h = h + index_points(self.first_feat(feats), group)
        h = torch.relu_(_bn_last(self.first_bn, h))
        for layer in self.rest:
            h = layer(h)
        return centres, h.amax(dim=2)


class PointNetEncoder(nn.Module):
    """PointNet++ SSG feature extractor (f_e) + FC head (f_s): (B, N, 3) -> (B, latent) in [0, 1].

    One instance per UGV role (``role`` is recorded so a checkpoint cannot be mixed up).
    """

    def __init__(self, cfg: PointNetConfig, role: str) -> None:
        super().__init__()
        if not cfg.sa_layers:
            raise ValueError("need at least one set-abstraction layer")
        self.cfg = cfg
        self.role = role
        layers: list[SetAbstraction] = []
        channels = 0
        for spec in cfg.sa_layers:
            layers.append(SetAbstraction(spec, channels))
            channels = spec.mlp[-1]
        self.sa = nn.ModuleList(layers)
        dims = [3 + channels, *cfg.global_mlp]
        self.global_mlp = nn.ModuleList(
            _LinearBNReLU(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True)
        )
        head: list[nn.Module] = []
        hdims = [dims[-1], *cfg.head_hidden]
        for a, b in zip(hdims[:-1], hdims[1:], strict=True):
            head += [nn.Linear(a, b, bias=False), nn.BatchNorm1d(b), nn.ReLU()]
        head.append(nn.Linear(hdims[-1], cfg.latent_dim))
        self.head = nn.Sequential(*head)

    @staticmethod
    def start_index(xyz: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        """FPS start: the valid point farthest from the sensor (first such in index order)."""
        r2 = xyz.square().sum(-1)
        if valid is not None:
            r2 = r2.masked_fill(~valid, -1.0)
        return r2.argmax(dim=1)

    def forward(self, xyz: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """xyz (B, N, 3) robot-frame metres, canonical order; valid (B, N) bool or None."""
        start: torch.Tensor | None = self.start_index(xyz, valid)
        feats: torch.Tensor | None = None
        for layer in self.sa:
            xyz, feats = layer(xyz, feats, valid, start)
            valid = None  # centres are always real points
            start = None  # FPS of the next layer starts at centre 0 (the same farthest point)
        assert feats is not None
        h = torch.cat([xyz * (1.0 / self.cfg.coord_scale_m), feats], dim=-1)
        for layer in self.global_mlp:
            h = layer(h)
        return torch.sigmoid(self.head(h.amax(dim=1)))

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())


def _bn_affine(bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Eval-mode BatchNorm as y = x * scale + shift."""
    assert bn.running_var is not None and bn.running_mean is not None
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return scale, bn.bias - bn.running_mean * scale


def _folded_linear(lin: nn.Linear, scale: torch.Tensor, shift: torch.Tensor) -> nn.Linear:
    out = nn.Linear(lin.in_features, lin.out_features, bias=True)
    out.weight.copy_(lin.weight * scale[:, None])
    bias = lin.bias * scale if lin.bias is not None else torch.zeros_like(shift)
    out.bias.copy_(bias + shift)
    return out


@torch.no_grad()
def fold_batchnorm(model: PointNetEncoder) -> PointNetEncoder:
    """An eval-only copy with every BatchNorm folded into the Linear before it (same outputs
    up to float rounding, ~15% less time on one core). The original is left untouched."""
    fused = copy.deepcopy(model).eval()
    for mod in fused.modules():
        if isinstance(mod, _LinearBNReLU):
            mod.linear = _folded_linear(mod.linear, *_bn_affine(mod.bn))
            mod.bn = nn.Identity()  # type: ignore[assignment]
        elif isinstance(mod, SetAbstraction):
            scale, shift = _bn_affine(mod.first_bn)
            mod.first_xyz = _folded_linear(mod.first_xyz, scale, shift)
            if mod.first_feat is not None:
                folded = nn.Linear(
                    mod.first_feat.in_features, mod.first_feat.out_features, bias=False
                )
                folded.weight.copy_(mod.first_feat.weight * scale[:, None])
                mod.first_feat = folded
            mod.first_bn = nn.Identity()  # type: ignore[assignment]
    head = list(fused.head)
    out: list[nn.Module] = []
    i = 0
    while i < len(head):
        lin, bn = head[i], head[i + 1] if i + 1 < len(head) else None
        if isinstance(lin, nn.Linear) and isinstance(bn, nn.BatchNorm1d):
            out.append(_folded_linear(lin, *_bn_affine(bn)))
            i += 2
        else:
            out.append(head[i])
            i += 1
    fused.head = nn.Sequential(*out)
    return fused


def pad_clouds(clouds: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Stack (N_i, 3) clouds into (B, max N, 3) + valid mask (None when all sizes are equal)."""
    if not clouds:
        raise ValueError("no clouds to batch")
    sizes = [int(c.shape[0]) for c in clouds]
    if min(sizes) == 0:
        raise ValueError("cannot encode an empty cloud")
    n = max(sizes)
    if all(s == n for s in sizes):
        return torch.stack(list(clouds)), None
    xyz = clouds[0].new_zeros(len(clouds), n, 3)
    valid = torch.zeros(len(clouds), n, dtype=torch.bool)
    for i, c in enumerate(clouds):
        xyz[i, : c.shape[0]] = c
        valid[i, : c.shape[0]] = True
    return xyz, valid
