"""Weight-independent PointNet++ grouping, computed once per cloud, for fast pre-training.

Why: in ``PointNetEncoder.forward`` farthest point sampling and the ball query depend only on the
point coordinates, never on the weights, yet on this CPU they are more than half the cost of a
training step (FPS is a 512-iteration loop). Pre-training visits every cloud many times, so we
run that part once per cloud (with the very same primitives the encoder uses) and keep the
indices; ``grouped_forward`` then runs the learned part of the network on them.

``grouped_forward(model, batch)`` equals ``model(xyz, valid)`` exactly (same modules, same
order of operations; the test checks it), in train mode as in eval mode. The indices are
stored as int16 (a cloud has at most ``max_points`` <= 32767 points).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ugv_client.pointnet import (
    PointNetConfig,
    PointNetEncoder,
    SetAbstraction,
    _bn_last,
    ball_query,
    farthest_point_sample,
    index_points,
    pad_clouds,
)

_INF = float("inf")


def grouping_key(cfg: PointNetConfig) -> str:
    """A short hash of the geometry-only part of the architecture (npoint, radius, nsample):
    cached indices are valid exactly as long as it is unchanged."""
    geo = [(s.npoint, s.radius_m, s.nsample) for s in cfg.sa_layers]
    return hashlib.sha256(json.dumps(geo).encode()).hexdigest()[:12]


@dataclass
class CloudGroups:
    """Per-layer FPS centre indices (B, S) and ball-query neighbour indices (B, S, K)."""

    centres: list[torch.Tensor]
    groups: list[torch.Tensor]


@torch.inference_mode()
def compute_groups(cfg: PointNetConfig, clouds: Sequence[torch.Tensor]) -> list[list[np.ndarray]]:
    """For each cloud: [centre_idx_1, group_idx_1, centre_idx_2, group_idx_2, ...] as int16.

    Mirrors ``PointNetEncoder.forward``/``SetAbstraction.forward`` exactly: the first layer's FPS
    starts at the valid point farthest from the sensor, later layers at centre 0; padding is
    masked out of the ball query. Clouds are processed as one padded batch.
    """
    xyz, valid = pad_clouds(clouds)
    start: torch.Tensor | None = PointNetEncoder.start_index(xyz, valid)
    out: list[list[np.ndarray]] = [[] for _ in clouds]
    for spec in cfg.sa_layers:
        idx, dist2 = farthest_point_sample(
            xyz, spec.npoint, valid=valid, start=start, return_distances=True
        )
        assert dist2 is not None
        if valid is not None:
            dist2 = dist2.masked_fill(~valid.unsqueeze(1), _INF)
        group = ball_query(dist2, spec.radius_m, spec.nsample)
        for i in range(len(clouds)):
            out[i].append(idx[i].numpy().astype(np.int16))
            out[i].append(group[i].numpy().astype(np.int16))
        xyz = index_points(xyz, idx)
        valid = None
        start = None
    return out


def stack_groups(per_cloud: Sequence[Sequence[np.ndarray]], n_layers: int) -> CloudGroups:
    """Per-cloud index lists (from ``compute_groups``) -> batched long tensors."""
    centres = [
        torch.from_numpy(np.stack([g[2 * i] for g in per_cloud]).astype(np.int64))
        for i in range(n_layers)
    ]
    groups = [
        torch.from_numpy(np.stack([g[2 * i + 1] for g in per_cloud]).astype(np.int64))
        for i in range(n_layers)
    ]
    return CloudGroups(centres, groups)


def _sa_forward(
    layer: SetAbstraction,
    xyz: torch.Tensor,
    feats: torch.Tensor | None,
    idx: torch.Tensor,
    group: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``SetAbstraction.forward`` after its FPS and ball query (same operations, same order)."""
    cfg = layer.cfg
    centres = index_points(xyz, idx)
    rel = (index_points(xyz, group) - centres.unsqueeze(2)) * (1.0 / cfg.radius_m)
    h = layer.first_xyz(rel)
    if layer.first_feat is not None:
        if feats is None:
            raise ValueError("this set-abstraction layer expects input features")
        h = h + index_points(layer.first_feat(feats), group)
    h = torch.relu(_bn_last(layer.first_bn, h))
    for sub in layer.rest:
        h = sub(h)
    return centres, h.amax(dim=2)


def grouped_forward(
    model: PointNetEncoder, xyz: torch.Tensor, groups: CloudGroups
) -> tuple[torch.Tensor, torch.Tensor]:
    """(latent (B, latent_dim) in [0, 1], pre-sigmoid logits) from padded xyz + cached indices.

    Padding rows of ``xyz`` are never indexed (the cached indices only point at valid points).
    """
    feats: torch.Tensor | None = None
    for layer, idx, group in zip(model.sa, groups.centres, groups.groups, strict=True):
        assert isinstance(layer, SetAbstraction)
        xyz, feats = _sa_forward(layer, xyz, feats, idx, group)
    assert feats is not None
    h = torch.cat([xyz * (1.0 / model.cfg.coord_scale_m), feats], dim=-1)
    for layer in model.global_mlp:
        h = layer(h)
    logits = model.head(h.amax(dim=1))
    return torch.sigmoid(logits), logits
