"""The proxy's channel decisions (no sockets): sizing, g(t), loss, outage, rayleigh position;
and the precise hold."""

from __future__ import annotations

import asyncio
import math
import secrets
import time

import numpy as np
import pytest

from ugvedge.channel import ShannonChannel, episode_channel
from ugvedge.codec import LsaCodec
from ugvedge.config import ChannelSettings
from ugvedge.frames import FrameError, build_uplink_frame, frame_bits
from ugvedge.v1 import common_pb2, edge_pb2
from uplink_proxy.hold import hold_until
from uplink_proxy.link import UplinkModel
from uplink_proxy.servicer import forwardable_metadata


@pytest.fixture(scope="module")
def codec() -> LsaCodec:
    return LsaCodec.fit(np.random.default_rng(3).random((300, 128)).astype(np.float32))


def frame(
    codec: LsaCodec, *, role: str = "front", slot: int = 0, k: int = 16, pair="p-1", seed: int = 0
):
    return build_uplink_frame(
        token=secrets.token_urlsafe(24),
        pair_id=pair,
        role=role,
        slot=slot,
        latent_z=np.full(k, 0.25, np.float32),
        k=k,
        codec=codec,
        dtype="float32",
        goal=(3.0, 0.1, 0.0) if role == "front" else None,
        scan_time_s=slot * 0.1,
        episode_seed=seed,
    )


def test_admit_matches_shannon_channel(codec: LsaCodec) -> None:
    cs = ChannelSettings(seed=7)
    model = UplinkModel(cs, max_hold_s=5.0)
    ref = ShannonChannel(episode_channel(cs, 200_003), "p-1")  # the in-process pair's channel
    for role in ("front", "rear"):
        for slot in range(30):
            f = frame(codec, role=role, slot=slot, k=1 + slot * 4, seed=200_003)
            adm = model.admit(f)
            g = ref.gain_db(role, slot)
            assert (adm.pair_id, adm.role, adm.slot) == ("p-1", role, slot)
            assert adm.episode_seed == 200_003
            unseeded = frame(codec, role=role, slot=slot, k=1 + slot * 4)
            assert adm.bits == frame_bits(f) == unseeded.ByteSize() * 8  # the seed is not N_b
            assert adm.gain_db == g
            assert adm.rate_bps == pytest.approx(ref.rate_bps(g), rel=1e-12)
            assert adm.t_up_s == pytest.approx(adm.bits / adm.rate_bps, rel=1e-12)
            assert adm.drop is None
            stamp = adm.stamp()
            assert (stamp.gain_db, stamp.bits_on_air, stamp.t_up_s) == (g, adm.bits, adm.t_up_s)


def test_bits_ignore_a_stamp_the_client_prefilled(codec: LsaCodec) -> None:
    model = UplinkModel(ChannelSettings(), max_hold_s=5.0)
    f = frame(codec, k=40)
    clean = model.admit(f).bits
    f.channel.CopyFrom(edge_pb2.ChannelStamp(gain_db=3.0, rate_bps=1e9, bits_on_air=9, t_up_s=1))
    assert model.admit(f).bits == clean


def test_loss_is_the_channels_deterministic_choice(codec: LsaCodec) -> None:
    cs = ChannelSettings(loss_prob=0.4, seed=11)
    model = UplinkModel(cs, max_hold_s=5.0)
    ref = ShannonChannel(episode_channel(cs, 0), "p-1")
    drops = [model.admit(frame(codec, role="rear", slot=s)).drop for s in range(200)]
    expected = ["loss" if ref.lost("rear", s) else None for s in range(200)]
    assert drops == expected
    assert 40 < drops.count("loss") < 120  # ~80 of 200


def test_outage_drops_frames_held_beyond_the_max(codec: LsaCodec) -> None:
    model = UplinkModel(ChannelSettings(levels_db=(-30.0,)), max_hold_s=0.05)
    adm = model.admit(frame(codec, k=127))
    assert adm.t_up_s > 0.05 and adm.drop == "outage"
    assert UplinkModel(ChannelSettings(levels_db=(30.0,)), 0.05).admit(frame(codec)).drop is None


def test_rayleigh_uses_the_nominal_distance(codec: LsaCodec) -> None:
    cs = ChannelSettings(mode="rayleigh", access_point_xy=(2.0, -1.0), nominal_distance_m=12.0)
    model = UplinkModel(cs, max_hold_s=1e9)
    ref = ShannonChannel(episode_channel(cs, 0), "p-1")
    for slot in range(10):
        adm = model.admit(frame(codec, slot=slot))
        assert adm.gain_db == pytest.approx(ref.gain_db("front", slot, (14.0, -1.0)), abs=1e-12)
        assert math.isfinite(adm.t_up_s)


def test_frames_that_name_no_uplink_are_refused(codec: LsaCodec) -> None:
    model = UplinkModel(ChannelSettings(), max_hold_s=5.0)
    f = frame(codec)
    f.role = common_pb2.ROLE_UNSPECIFIED
    with pytest.raises(FrameError) as info:
        model.admit(f)
    assert info.value.code == "INVALID_ARGUMENT"
    f = frame(codec)
    f.pair_id = ""
    with pytest.raises(FrameError, match="pair_id"):
        model.admit(f)


def test_channel_cache_is_bounded(codec: LsaCodec) -> None:
    model = UplinkModel(ChannelSettings(), max_hold_s=5.0)
    for i in range(2500):
        model.channel(f"pair-{i}", 0)
        model.channel(f"pair-{i}", 1 + i)  # a pair's next episode: another channel
    assert len(model._channels) == 4096
    assert model.channel("pair-2499", 2500) is model.channel("pair-2499", 2500)


def test_episode_seed_keys_the_gain_sequence(codec: LsaCodec) -> None:
    """Slots restart at 0 every episode: two episodes (layout seeds) of one pair get different
    gain and loss sequences, the same seed the same ones (in any process: a fresh model), and
    each is the in-process pair's channel of that episode (ugvedge.channel.episode_channel)."""
    cs = ChannelSettings(seed=3, loss_prob=0.3)

    def episode(model: UplinkModel, seed: int) -> list[tuple[float, bool]]:
        return [
            ((a := model.admit(frame(codec, role=r, slot=t, seed=seed))).gain_db, a.drop is None)
            for t in range(40)
            for r in ("front", "rear")
        ]

    model = UplinkModel(cs, max_hold_s=1e9)
    a, b = episode(model, 200_003), episode(model, 200_004)
    assert a != b
    assert sum(x[0] != y[0] for x, y in zip(a, b, strict=True)) > 40  # most of the 80 gains
    assert [x[1] for x in a] != [y[1] for y in b]  # the loss pattern, too
    assert episode(model, 200_003) == a == episode(UplinkModel(cs, max_hold_s=1e9), 200_003)
    ref = ShannonChannel(episode_channel(cs, 200_004), "p-1")
    assert [g for g, _ in b] == [ref.gain_db(r, t) for t in range(40) for r in ("front", "rear")]
    assert [ok for _, ok in b] == [not ref.lost(r, t) for t in range(40) for r in ("front", "rear")]


def test_hold_until_never_returns_early_and_ends_near_the_deadline() -> None:
    async def run(spin_s: float) -> list[float]:
        errors = []
        for i in range(40):
            deadline = time.perf_counter() + 0.002 + 0.0003 * i
            t = await hold_until(deadline, spin_s)
            assert t >= deadline and time.perf_counter() >= deadline
            errors.append(t - deadline)
        return errors

    errors = asyncio.run(run(0.001))
    assert float(np.median(errors)) < 0.001  # typically a few microseconds
    assert asyncio.run(hold_until(time.perf_counter() - 1.0, 0.001)) > 0  # past: at once


def test_forwardable_metadata_drops_transport_keys() -> None:
    md = [("x-trace", "1"), ("user-agent", "grpc"), ("grpc-timeout", "1S"), (":path", "/x")]
    assert forwardable_metadata(md) == (("x-trace", "1"),)
    assert forwardable_metadata(None) == ()
