"""The uplink model shared by the proxy and the in-process training env (DESIGN.md section 6).

r = B log2(1 + p g / N0) and T_up = bits / r. The channel gain g of one UGV in one slot is a pure
function of (channel seed, pair id, role, slot) — plus the UGV's position in ``rayleigh`` mode — so
any process (the proxy, the training env, a test) computes the same g for the same slot without
sharing state.

Slots restart at 0 every episode, so one channel seed would give every episode the same gain (and
loss) sequence. Both the proxy and the in-process pair therefore run the channel of
``episode_channel(settings, layout seed)``: the proxy reads the layout seed from the frame
(``UplinkFrame.episode_seed``), the in-process pair knows it from its reset.

Randomness: a Philox counter-based generator keyed by a BLAKE2b hash of those values, read through
``random_raw`` (the raw bit stream of a numpy BitGenerator is guaranteed stable across numpy
versions, unlike ``Generator`` distribution methods), and turned into a uniform in (0, 1) here.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from ugvedge.config import ROLES, ChannelSettings

_TWO_POW_53 = float(2**53)


@dataclass(frozen=True)
class ChannelSample:
    """What the proxy stamps into a frame: gain, rate, bits on air and the resulting delay."""

    gain_db: float
    rate_bps: float
    bits: int
    t_up_s: float


EPISODE_SEED_STRIDE = 1_000_003  # > every layout seed in use: (channel, layout) seeds never collide


def episode_channel(channel: ChannelSettings, layout_seed: int) -> ChannelSettings:
    """The channel settings of one episode: channel seed = ``channel.seed * 1_000_003 + layout
    seed``, so every episode (layout seed) has its own gain and loss sequence. The one function
    the proxy (per frame's ``episode_seed``) and the in-process pair (per reset) both use."""
    seed = int(layout_seed)
    if seed < 0:
        raise ValueError(f"layout_seed must be >= 0, got {layout_seed}")
    return channel.model_copy(update={"seed": int(channel.seed) * EPISODE_SEED_STRIDE + seed})


def stable_uniform(*key: object) -> float:
    """A uniform draw in the open interval (0, 1), a pure function of ``key`` in any process."""
    text = "\x1f".join(str(part) for part in key).encode()
    digest = hashlib.blake2b(text, digest_size=16).digest()
    philox_key = np.frombuffer(digest, dtype="<u8").astype(np.uint64)
    raw = int(np.random.Philox(key=philox_key).random_raw())
    return ((raw >> 11) + 0.5) / _TWO_POW_53


def db_to_linear(gain_db: float) -> float:
    return 10.0 ** (gain_db / 10.0)


def linear_to_db(gain: float) -> float:
    return 10.0 * math.log10(gain)


class ShannonChannel:
    """The uplink of one UGV pair: per-(role, slot) gain, Shannon rate, T_up and frame loss."""

    def __init__(self, settings: ChannelSettings, pair_id: str) -> None:
        if not pair_id:
            raise ValueError("pair_id must be a non-empty string")
        self.settings = settings
        self.pair_id = pair_id
        if settings.mode == "levels" and not settings.levels_db:
            raise ValueError("channel.levels_db must list at least one gain level in levels mode")

    # -- gains -------------------------------------------------------------------------------
    def gain_db(
        self, role: str, slot: int, position_xy: tuple[float, float] | None = None
    ) -> float:
        """g(t) of ``role`` in ``slot`` in dB; ``position_xy`` (world metres) is needed in rayleigh
        mode and ignored in levels mode."""
        _check_role(role)
        s = self.settings
        u = stable_uniform("gain", s.seed, self.pair_id, role, int(slot))
        if s.mode == "levels":
            levels = s.levels_db
            return float(levels[min(int(u * len(levels)), len(levels) - 1)])
        if position_xy is None:
            raise ValueError("rayleigh channel mode needs the UGV's position_xy to compute d")
        dx = float(position_xy[0]) - s.access_point_xy[0]
        dy = float(position_xy[1]) - s.access_point_xy[1]
        if not (math.isfinite(dx) and math.isfinite(dy)):
            raise ValueError(f"position_xy must be finite, got {position_xy!r}")
        d = max(math.hypot(dx, dy), s.min_distance_m)
        fading = -math.log(u)  # unit-mean exponential power (Rayleigh amplitude), u in (0, 1)
        return linear_to_db(d ** (-s.alpha) * fading)

    # -- rate and delay ----------------------------------------------------------------------
    def rate_bps(self, gain_db: float) -> float:
        """Shannon rate B log2(1 + p g / N0) in bit/s."""
        s = self.settings
        snr = s.power_w * db_to_linear(float(gain_db)) / s.noise_w
        return s.bandwidth_hz * math.log2(1.0 + snr)

    def t_up_s(self, bits: int, gain_db: float) -> float:
        """Uplink latency of ``bits`` at ``gain_db``: bits / r (inf if the rate underflows to 0)."""
        if bits < 0:
            raise ValueError(f"bits must be >= 0, got {bits}")
        rate = self.rate_bps(gain_db)
        if rate <= 0.0:
            return math.inf
        return bits / rate

    def sample(
        self, role: str, slot: int, bits: int, position_xy: tuple[float, float] | None = None
    ) -> ChannelSample:
        """Gain, rate and T_up of one frame of ``bits`` bits — what the proxy stamps."""
        g = self.gain_db(role, slot, position_xy)
        rate = self.rate_bps(g)
        return ChannelSample(gain_db=g, rate_bps=rate, bits=int(bits), t_up_s=self.t_up_s(bits, g))

    # -- loss --------------------------------------------------------------------------------
    def lost(self, role: str, slot: int) -> bool:
        """Whether ``role``'s frame of ``slot`` is dropped (probability ``loss_prob``)."""
        _check_role(role)
        p = self.settings.loss_prob
        if p <= 0.0:
            return False
        return stable_uniform("loss", self.settings.seed, self.pair_id, role, int(slot)) < p


def _check_role(role: str) -> None:
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
