"""What the emulated uplink does to one frame: size it, sample g(t), decide hold or drop.

Pure (no gRPC, no clock): the proxy's stream pump calls ``UplinkModel.admit`` once per frame and
acts on the ``Admission`` it gets back, so the channel decisions are testable on their own and
identical to the core's ``ShannonChannel`` for the same settings.

Channel realization: a frame travels on the channel of ``episode_channel(settings,
frame.episode_seed)`` for its pair, the function the in-process pair (training/pair_loop.py) uses
per episode, so a distributed run sees the same g(t), loss and T_up as the in-process run, every
episode, and episodes do not share one gain sequence (slots restart at 0 every episode).

Rayleigh mode needs the UGV's distance to the access point; uplink frames carry no position
(the proto stays as it is), so the proxy places every UGV at ``channel.nominal_distance_m`` from
``channel.access_point_xy``. Levels mode (the paper's experiment, the default) needs no position.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal

from ugvedge.channel import ShannonChannel, episode_channel
from ugvedge.config import ChannelSettings
from ugvedge.frames import FrameError, frame_bits, role_from_proto
from ugvedge.v1 import edge_pb2

DropReason = Literal["loss", "outage"]

_MAX_CACHED_CHANNELS = 4096  # (pair, episode seed) channels kept; a pair uses one per episode


@dataclass(frozen=True)
class Admission:
    """The channel's verdict on one frame: who sent it, its size, g(t), rate, T_up, and whether
    it is dropped (``drop`` = "loss" for the configured loss probability, "outage" when T_up is
    beyond the longest hold the proxy is willing to emulate)."""

    pair_id: str
    role: str
    slot: int
    episode_seed: int
    bits: int
    gain_db: float
    rate_bps: float
    t_up_s: float
    drop: DropReason | None

    def stamp(self) -> edge_pb2.ChannelStamp:
        return edge_pb2.ChannelStamp(
            gain_db=self.gain_db,
            rate_bps=self.rate_bps,
            bits_on_air=self.bits,
            t_up_s=self.t_up_s,
        )


class UplinkModel:
    """One ShannonChannel per (pair, episode seed) (bounded LRU cache), applied to frames as
    they arrive."""

    def __init__(self, settings: ChannelSettings, max_hold_s: float) -> None:
        self.settings = settings
        self.max_hold_s = float(max_hold_s)
        ap_x, ap_y = settings.access_point_xy
        # Where the proxy assumes a UGV is in rayleigh mode (see module docstring).
        self.nominal_position_xy = (ap_x + settings.nominal_distance_m, ap_y)
        self._channels: OrderedDict[tuple[str, int], ShannonChannel] = OrderedDict()

    def channel(self, pair_id: str, episode_seed: int) -> ShannonChannel:
        """The channel of ``pair_id`` in the episode of layout ``episode_seed``."""
        key = (pair_id, int(episode_seed))
        ch = self._channels.get(key)
        if ch is None:
            ch = ShannonChannel(episode_channel(self.settings, key[1]), pair_id)
            self._channels[key] = ch
            if len(self._channels) > _MAX_CACHED_CHANNELS:
                self._channels.popitem(last=False)
        else:
            self._channels.move_to_end(key)
        return ch

    def admit(self, frame: edge_pb2.UplinkFrame) -> Admission:
        """Size and sample one frame. FrameError(INVALID_ARGUMENT) if the frame does not say
        whose uplink it travels on (no pair id or no role): the channel cannot be sampled."""
        if not frame.pair_id:
            raise FrameError("INVALID_ARGUMENT", f"frame of slot {frame.slot} has no pair_id")
        role = role_from_proto(frame.role)
        slot = int(frame.slot)
        bits = frame_bits(frame)
        episode_seed = int(frame.episode_seed)
        ch = self.channel(frame.pair_id, episode_seed)
        position = self.nominal_position_xy if self.settings.mode == "rayleigh" else None
        sample = ch.sample(role, slot, bits, position)
        drop: DropReason | None = None
        if ch.lost(role, slot):
            drop = "loss"
        elif not math.isfinite(sample.t_up_s) or sample.t_up_s > self.max_hold_s:
            drop = "outage"
        return Admission(
            pair_id=frame.pair_id,
            role=role,
            slot=slot,
            episode_seed=episode_seed,
            bits=bits,
            gain_db=sample.gain_db,
            rate_bps=sample.rate_bps,
            t_up_s=sample.t_up_s,
            drop=drop,
        )
