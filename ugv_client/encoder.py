"""The UGV's on-board static compressor: raw LiDAR scan (N, 3) -> latent x in [0, 1]^128.

``OnboardEncoder`` = ``ScanPreprocessor`` (crop, voxel centroids, canonical order, cap) +
``PointNetEncoder`` for one role, run under ``torch.inference_mode``. Checkpoints hold the
role, the architecture, the preprocessing parameters and the weights, so a trained encoder is
always run with the preprocessing it was trained with. The caller sets the process's torch
threads (``settings.encoder.torch_threads``); this class does not touch global state.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ugv_client.pointnet import PointNetConfig, PointNetEncoder, fold_batchnorm, pad_clouds
from ugv_client.scan_preprocess import ScanPreprocessor
from ugvedge.config import ROLES, Settings
from ugvedge.stage_clock import StageClock, stage

CHECKPOINT_FORMAT = "ugvedge.pointnet_encoder/1"


class EncoderCheckpointError(RuntimeError):
    """A checkpoint that is missing, of another format or role, or does not fit its config."""


class OnboardEncoder:
    """Preprocess + PointNet++ for one UGV role; ``encode(scan) -> float32 (latent_dim,)``."""

    def __init__(
        self,
        model: PointNetEncoder,
        preprocessor: ScanPreprocessor,
        *,
        trained: bool,
        meta: dict[str, Any] | None = None,
    ) -> None:
        if model.role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {model.role!r}")
        self.model = model.eval()
        # Inference runs a BatchNorm-folded snapshot of the weights taken here.
        self._inference_model = fold_batchnorm(self.model)
        self.preprocessor = preprocessor
        self.trained = trained
        self.meta = dict(meta or {})
        # timing points of `ugvedge bench slot` (ugvedge.stage_clock); None: not timed
        self.stage_clock: StageClock | None = None

    @property
    def role(self) -> str:
        return self.model.role

    @property
    def latent_dim(self) -> int:
        return self.model.cfg.latent_dim

    @classmethod
    def untrained(cls, settings: Settings, role: str) -> OnboardEncoder:
        """A freshly initialised network (seeded): for speed benchmarks and as training start."""
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        enc = settings.encoder
        cfg = PointNetConfig.from_settings(enc, settings.codec.latent_dim)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(enc.init_seed + ROLES.index(role))
            model = PointNetEncoder(cfg, role)
        return cls(model, ScanPreprocessor.from_settings(enc), trained=False)

    # ------------------------------------------------------------------ inference

    def preprocess(self, scan: np.ndarray) -> np.ndarray:
        """(N, 3) scan -> (M, 3) float32 canonical voxel centroids (raises ScanError)."""
        return self.preprocessor(scan)

    def encode(self, scan: np.ndarray) -> np.ndarray:
        """One scan (N, 3) float32 in the robot frame -> float32 (latent_dim,) in [0, 1]."""
        return self.encode_batch([scan])[0]

    def encode_batch(self, scans: Sequence[np.ndarray]) -> np.ndarray:
        """Scans of any sizes -> (B, latent_dim); equal to encoding them one by one."""
        clock = self.stage_clock
        with stage(clock, f"preprocess.{self.role}"):
            clouds = [torch.from_numpy(self.preprocess(s)) for s in scans]
        with stage(clock, f"encode.{self.role}"):  # the network forward
            return self.encode_clouds(clouds)

    def encode_clouds(self, clouds: Sequence[torch.Tensor]) -> np.ndarray:
        """Already-preprocessed (M_i, 3) clouds -> (B, latent_dim) float32."""
        xyz, valid = pad_clouds(clouds)
        with torch.inference_mode():
            out = self._inference_model(xyz, valid)
        return out.numpy().astype(np.float32, copy=False)

    # ------------------------------------------------------------------ checkpoints

    def save(self, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
        """Write a self-describing checkpoint (weights + config + preprocessing + meta)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        merged = {**self.meta, **(meta or {})}
        torch.save(
            {
                "format": CHECKPOINT_FORMAT,
                "role": self.role,
                "trained": self.trained,
                "config": self.model.cfg.to_dict(),
                "preprocess": self.preprocessor.describe(),
                "state_dict": self.model.state_dict(),
                "meta": merged,
            },
            p,
        )
        return p

    @classmethod
    def load(cls, path: str | Path, *, role: str | None = None) -> OnboardEncoder:
        """Load a checkpoint; ``role`` (if given) must match the one it was trained for."""
        p = Path(path)
        if not p.is_file():
            raise EncoderCheckpointError(f"encoder checkpoint not found: {p}")
        try:
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as exc:  # corrupt file, pickle refused, ...
            raise EncoderCheckpointError(f"cannot read encoder checkpoint {p}: {exc}") from exc
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise EncoderCheckpointError(f"{p} is not a {CHECKPOINT_FORMAT} checkpoint")
        if role is not None and ckpt["role"] != role:
            raise EncoderCheckpointError(f"{p} is the {ckpt['role']!r} encoder, asked for {role!r}")
        try:
            model = PointNetEncoder(PointNetConfig.from_dict(ckpt["config"]), ckpt["role"])
            model.load_state_dict(ckpt["state_dict"])
            pre = ScanPreprocessor(**ckpt["preprocess"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise EncoderCheckpointError(f"checkpoint {p} does not fit its config: {exc}") from exc
        return cls(model, pre, trained=bool(ckpt.get("trained", False)), meta=ckpt.get("meta"))
