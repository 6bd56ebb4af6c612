"""The UGV's per-slot on-board step, written once: scan -> PointNet++ latent -> LSA k -> frame.

Both the distributed UGV client (ugv_client/client.py, ``step``) and the in-process pair of
training (training/pair_loop.py, ``latent`` + ``frame``: the same two calls) build their frames
here, so the bits a frame carries, and therefore T_up, are the same in both.
The stack holds the role's encoder and codec basis (the edge must hold the same basis: the Join
reply names its version and ``check_codec`` refuses a mismatch).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ugv_client.encoder import OnboardEncoder
from ugvedge.codec import LsaCodec, PrefixCodec
from ugvedge.config import ROLES, Settings
from ugvedge.frames import StreamBinding, build_uplink_frame
from ugvedge.stage_clock import StageClock, stage
from ugvedge.v1 import edge_pb2

log = logging.getLogger(__name__)


class CodecMismatchError(RuntimeError):
    """The edge decodes with another codec basis than this UGV encodes with."""


@dataclass(frozen=True)
class OnboardStep:
    """One slot's on-board result and how long its stages took."""

    frame: edge_pb2.UplinkFrame
    latent: np.ndarray  # x, (latent_dim,) float32 in [0, 1]
    encode_s: float  # PointNet++ (with preprocessing)
    compress_s: float  # LSA projection + frame build


class OnboardStack:
    """Encoder + codec of one role; ``step(...)`` builds the slot's UplinkFrame."""

    def __init__(
        self,
        role: str,
        encoder: OnboardEncoder,
        codec: LsaCodec | PrefixCodec,
        *,
        dtype: str = "float32",
    ) -> None:
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        if encoder.role != role:
            raise ValueError(f"encoder is the {encoder.role!r} network, not {role!r}")
        if encoder.latent_dim != codec.latent_dim:
            raise ValueError(
                f"encoder latent_dim {encoder.latent_dim} != codec latent_dim {codec.latent_dim}"
            )
        self.role = role
        self.encoder = encoder
        self.codec = codec
        self.dtype = dtype
        self._stage_clock: StageClock | None = None

    @classmethod
    def from_artifacts(
        cls,
        settings: Settings,
        role: str,
        *,
        models_dir: str | Path | None = None,
        allow_untrained_encoder: bool = False,
    ) -> OnboardStack:
        """The shipped, hash-verified encoder and codec of ``role``.

        ``allow_untrained_encoder``: when no trained encoder is registered, run a seeded untrained
        network instead (stand-in runs and tests only; logged as a warning, never silently)."""
        from ugv_client.artifacts_loader import ModelArtifactError, load_encoder, load_role_codec

        try:
            encoder = load_encoder(settings, role, models_dir=models_dir)
        except ModelArtifactError as exc:
            if not allow_untrained_encoder:
                raise
            log.warning("%s: UNTRAINED encoder (stand-in): %s", role, exc)
            encoder = OnboardEncoder.untrained(settings, role)
        codec = load_role_codec(settings, role, models_dir=models_dir)
        return cls(role, encoder, codec, dtype=settings.codec.dtype)

    @property
    def stage_clock(self) -> StageClock | None:
        """Timing points of `ugvedge bench slot` (ugvedge.stage_clock), shared with the
        encoder; None (the default): not timed."""
        return self._stage_clock

    @stage_clock.setter
    def stage_clock(self, clock: StageClock | None) -> None:
        self._stage_clock = clock
        self.encoder.stage_clock = clock

    @property
    def encoder_version(self) -> str:
        """What the UGV tells the edge on Join: trained checkpoint id, or 'untrained'."""
        if not self.encoder.trained:
            return "untrained"
        return str(self.encoder.meta.get("version") or self.encoder.meta.get("sha256") or "trained")

    def check_codec(self, codec_id: str, codec_version: str) -> None:
        """Refuse to run against an edge holding another basis (frames would decode wrong)."""
        if codec_id != self.codec.codec_id or codec_version != self.codec.version:
            raise CodecMismatchError(
                f"{self.role}: the edge decodes with {codec_id}@{codec_version}, this UGV encodes "
                f"with {self.codec.codec_id}@{self.codec.version}; ship the same models/ to both"
            )

    def latent(self, points: np.ndarray) -> np.ndarray:
        """Raw scan (N, 3) -> x (latent_dim,) float32."""
        return self.encoder.encode(points)

    def binding(self, token: str, pair_id: str) -> StreamBinding:
        """The session fields this UGV's Control stream is bound with (its metadata)."""
        return StreamBinding(
            token=token,
            pair_id=pair_id,
            role=self.role,
            codec_id=self.codec.codec_id,
            codec_version=self.codec.version,
            dtype=self.dtype,
        )

    def frame(
        self,
        latent: np.ndarray,
        *,
        k: int,
        slot: int,
        goal: Sequence[float] | None,
        episode_seed: int,
        position_xy: Sequence[float] | None = None,
    ) -> edge_pb2.UplinkFrame:
        """x -> its first k LSA coefficients -> the slot's UplinkFrame (no channel stamp);
        ``episode_seed`` is the world's layout seed of the episode the scan belongs to,
        ``position_xy`` the UGV's true position (emulator bookkeeping, rayleigh mode)."""
        clock = self._stage_clock
        with stage(clock, f"codec.{self.role}"):
            z = self.codec.encode(latent, int(k))
        with stage(clock, f"frame.{self.role}"):
            return build_uplink_frame(
                role=self.role,
                slot=slot,
                latent_z=z,
                dtype=self.dtype,
                goal=goal if self.role == "front" else None,
                episode_seed=episode_seed,
                position_xy=position_xy,
            )

    def step(
        self,
        points: np.ndarray,
        *,
        k: int,
        slot: int,
        goal: Sequence[float] | None,
        episode_seed: int,
        position_xy: Sequence[float] | None = None,
    ) -> OnboardStep:
        """The whole on-board slot: encode the scan and build the frame with ``k`` components."""
        t0 = time.perf_counter()
        x = self.latent(points)
        t1 = time.perf_counter()
        frame = self.frame(
            x, k=k, slot=slot, goal=goal, episode_seed=episode_seed, position_xy=position_xy
        )
        t2 = time.perf_counter()
        return OnboardStep(frame=frame, latent=x, encode_s=t1 - t0, compress_s=t2 - t1)
