"""What the emulated uplink does to one frame: size it, sample g(t), decide hold or drop.

Pure (no gRPC, no clock): the proxy's stream pump calls ``UplinkModel.admit`` once per frame and
acts on the ``Admission`` it gets back, so the channel decisions are testable on their own and
identical to the core's ``ShannonChannel`` for the same settings.

Channel realization: a frame travels on the channel of ``episode_channel(settings,
frame.emulation.episode_seed)`` for its pair, the function the in-process pair
(training/pair_loop.py) uses per episode, so a distributed run sees the same g(t), loss and T_up
as the in-process run, every episode, and episodes do not share one gain sequence (slots restart
at 0 every episode).

Rayleigh mode needs the UGV's distance to the access point: the frame's emulation bookkeeping
carries the UGV's true position (``UplinkFrame.emulation.position``, not counted in N_b), the
position the in-process pipeline uses, so both paths see the same gain there too. Whose uplink a
frame travels on (pair, role) comes from its stream's binding, not from the frame.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

from ugvedge.channel import ShannonChannel, episode_channel
from ugvedge.config import ChannelSettings
from ugvedge.frames import FrameError, frame_bits, frame_position
from ugvedge.slot_rules import DropReason, uplink_drop
from ugvedge.v1 import edge_pb2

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

    def admit(self, frame: edge_pb2.UplinkFrame, pair_id: str, role: str) -> Admission:
        """Size and sample one frame of ``pair_id``/``role`` (its stream's binding).
        FrameError(INVALID_ARGUMENT) for a rayleigh-mode frame without the UGV's position, or a
        position that is not finite: the channel cannot be sampled."""
        slot = int(frame.slot)
        bits = frame_bits(frame)
        episode_seed = int(frame.emulation.episode_seed)
        ch = self.channel(pair_id, episode_seed)
        position = None
        if self.settings.mode == "rayleigh":
            position = frame_position(frame)
            if position is None:
                raise FrameError(
                    "INVALID_ARGUMENT",
                    f"rayleigh channel mode needs the UGV's position (emulation.position) in "
                    f"every frame; slot {slot} of {pair_id}/{role} has none",
                )
        try:
            sample = ch.sample(role, slot, bits, position)
        except ValueError as exc:
            raise FrameError("INVALID_ARGUMENT", str(exc)) from None
        drop = uplink_drop(ch.lost(role, slot), sample.t_up_s, self.max_hold_s)
        return Admission(
            pair_id=pair_id,
            role=role,
            slot=slot,
            episode_seed=episode_seed,
            bits=bits,
            gain_db=sample.gain_db,
            rate_bps=sample.rate_bps,
            t_up_s=sample.t_up_s,
            drop=drop,
        )
