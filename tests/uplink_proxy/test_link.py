"""The proxy's channel decisions (no sockets): sizing, g(t), loss, outage, rayleigh position;
the binding it passes on; and the precise hold."""

from __future__ import annotations

import asyncio
import math
import secrets
import time

import numpy as np
import pytest

from ugvedge.channel import ShannonChannel, episode_channel
from ugvedge.config import ChannelSettings
from ugvedge.frames import (
    FrameError,
    StreamBinding,
    build_uplink_frame,
    frame_bits,
    frame_bits_for_k,
)
from ugvedge.v1 import edge_pb2
from uplink_proxy.hold import hold_until
from uplink_proxy.link import UplinkModel
from uplink_proxy.servicer import forwardable_metadata


def frame(
    *,
    role: str = "front",
    slot: int = 0,
    k: int = 16,
    seed: int = 0,
    position: tuple[float, float] | None = None,
) -> edge_pb2.UplinkFrame:
    return build_uplink_frame(
        role=role,
        slot=slot,
        latent_z=np.full(k, 0.25, np.float32),
        dtype="float32",
        goal=(3.0, 0.1, 0.0) if role == "front" else None,
        episode_seed=seed,
        position_xy=position,
    )


@pytest.mark.parametrize("mode", ["levels", "markov"])
def test_admit_matches_shannon_channel(mode: str) -> None:
    cs = ChannelSettings(mode=mode, seed=7)
    model = UplinkModel(cs, max_hold_s=5.0)
    ref = ShannonChannel(episode_channel(cs, 200_003), "p-1")  # the in-process pair's channel
    for role in ("front", "rear"):
        for slot in range(30):
            f = frame(role=role, slot=slot, k=1 + slot * 4, seed=200_003)
            adm = model.admit(f, "p-1", role)  # pair and role: the stream's binding
            g = ref.gain_db(role, slot)
            assert (adm.pair_id, adm.role, adm.slot) == ("p-1", role, slot)
            assert adm.episode_seed == 200_003
            unseeded = frame(role=role, slot=slot, k=1 + slot * 4)
            assert adm.bits == frame_bits(f) == unseeded.ByteSize() * 8  # the seed is not N_b
            assert adm.bits == frame_bits_for_k(role, 1 + slot * 4, "float32", slot)
            assert adm.gain_db == g
            assert adm.rate_bps == pytest.approx(ref.rate_bps(g), rel=1e-12)
            assert adm.t_up_s == pytest.approx(adm.bits / adm.rate_bps, rel=1e-12)
            assert adm.drop is None
            stamp = adm.stamp()
            assert (stamp.gain_db, stamp.bits_on_air, stamp.t_up_s) == (g, adm.bits, adm.t_up_s)


def test_bits_ignore_a_stamp_the_client_prefilled() -> None:
    model = UplinkModel(ChannelSettings(mode="levels"), max_hold_s=5.0)
    f = frame(k=40)
    clean = model.admit(f, "p-1", "front").bits
    f.channel.CopyFrom(edge_pb2.ChannelStamp(gain_db=3.0, rate_bps=1e9, bits_on_air=9, t_up_s=1))
    assert model.admit(f, "p-1", "front").bits == clean


def test_bits_and_t_up_ignore_the_emulation_fields() -> None:
    """episode_seed and position are the emulator's bookkeeping: N_b (hence T_up at a given
    gain) is the same whatever layout seed or place a frame carries, and equals the size of the
    same frame without them."""
    for role in ("front", "rear"):
        for slot, k in ((0, 1), (7, 16), (300, 127)):
            bare = frame(role=role, slot=slot, k=k)
            assert not bare.HasField("emulation")
            n_b = frame_bits(bare)
            assert n_b == bare.ByteSize() * 8 == frame_bits_for_k(role, k, "float32", slot)
            for seed, pos in ((200_003, None), (0, (3.5, -2.25)), (2**64 - 1, (1e6, -1e6))):
                f = frame(role=role, slot=slot, k=k, seed=seed, position=pos)
                assert f.HasField("emulation")
                assert f.ByteSize() > bare.ByteSize()  # they are on the wire ...
                assert frame_bits(f) == n_b  # ... but not in N_b
    # Same channel (levels mode ignores the position), same slot: the same bits, g and T_up
    # with or without a position; another episode seed changes g, never the bits.
    cs = ChannelSettings(mode="levels", seed=5)
    model = UplinkModel(cs, max_hold_s=1e9)
    for slot in range(20):
        a = model.admit(frame(slot=slot, k=64, seed=9), "p-1", "front")
        b = model.admit(frame(slot=slot, k=64, seed=9, position=(8.0, 4.0)), "p-1", "front")
        c = model.admit(frame(slot=slot, k=64, seed=10, position=(8.0, 4.0)), "p-1", "front")
        assert (a.bits, a.gain_db, a.t_up_s) == (b.bits, b.gain_db, b.t_up_s)
        assert c.bits == a.bits
        ref = ShannonChannel(episode_channel(cs, 10), "p-1")
        assert c.t_up_s == pytest.approx(ref.t_up_s(a.bits, c.gain_db), rel=1e-12)


def test_loss_is_the_channels_deterministic_choice() -> None:
    cs = ChannelSettings(mode="levels", loss_prob=0.4, seed=11)
    model = UplinkModel(cs, max_hold_s=5.0)
    ref = ShannonChannel(episode_channel(cs, 0), "p-1")
    drops = [model.admit(frame(role="rear", slot=s), "p-1", "rear").drop for s in range(200)]
    expected = ["loss" if ref.lost("rear", s) else None for s in range(200)]
    assert drops == expected
    assert 40 < drops.count("loss") < 120  # ~80 of 200


def test_outage_drops_frames_held_beyond_the_max() -> None:
    model = UplinkModel(ChannelSettings(mode="levels", levels_db=(-30.0,)), max_hold_s=0.05)
    adm = model.admit(frame(k=127), "p-1", "front")
    assert adm.t_up_s > 0.05 and adm.drop == "outage"
    fast = UplinkModel(ChannelSettings(mode="levels", levels_db=(30.0,)), 0.05)
    assert fast.admit(frame(), "p-1", "front").drop is None


def test_rayleigh_uses_the_frames_true_position() -> None:
    cs = ChannelSettings(mode="rayleigh", access_point_xy=(2.0, -1.0))
    model = UplinkModel(cs, max_hold_s=1e9)
    ref = ShannonChannel(episode_channel(cs, 0), "p-1")
    for role in ("front", "rear"):
        for slot in range(10):
            pos = (14.0 - 1.3 * slot, -1.0 + 0.7 * slot)
            adm = model.admit(frame(role=role, slot=slot, position=pos), "p-1", role)
            assert adm.gain_db == ref.gain_db(role, slot, pos)
            assert adm.rate_bps == pytest.approx(ref.rate_bps(adm.gain_db), rel=1e-12)
            assert adm.t_up_s == pytest.approx(adm.bits / adm.rate_bps, rel=1e-12)
            assert math.isfinite(adm.t_up_s)
    # the place matters: same slot, fading and shadowing field, another distance to the AP
    near = model.admit(frame(slot=3, position=(2.5, -1.0)), "p-1", "front")
    far = model.admit(frame(slot=3, position=(80.0, -1.0)), "p-1", "front")
    assert near.gain_db == ref.gain_db("front", 3, (2.5, -1.0))
    assert far.gain_db == ref.gain_db("front", 3, (80.0, -1.0))
    assert near.gain_db > far.gain_db + 20.0  # alpha 3: -10 * 3 * log10(80 / 2.5) ~ -45 dB
    assert near.bits == far.bits


def test_rayleigh_frame_without_a_position_is_refused() -> None:
    model = UplinkModel(ChannelSettings(mode="rayleigh"), max_hold_s=1e9)
    for f in (frame(), frame(seed=200_003)):  # no emulation at all / a seed but no position
        with pytest.raises(FrameError) as info:
            model.admit(f, "p-1", "front")
        assert info.value.code == "INVALID_ARGUMENT"
        assert "position" in info.value.message and "p-1/front" in info.value.message
    f = frame(position=(1.0, 2.0))
    f.emulation.position.x_m = math.nan  # build_uplink_frame refuses it; a raw client may not
    with pytest.raises(FrameError) as info:
        model.admit(f, "p-1", "front")
    assert info.value.code == "INVALID_ARGUMENT"
    # the other modes need no position
    levels = UplinkModel(ChannelSettings(mode="levels"), 1e9)
    assert math.isfinite(levels.admit(frame(), "p-1", "front").t_up_s)


def test_the_binding_passes_the_proxy_intact() -> None:
    """The proxy reads pair and role from the stream's binding and forwards the metadata: the
    binding the upstream parses is the client's, whatever transport keys travel with it."""
    b = StreamBinding(secrets.token_urlsafe(24), "p-1", "rear", "lsa", "abc123", "float16")
    md = [
        (":authority", "proxy"),
        ("user-agent", "grpc-python"),
        ("grpc-accept-encoding", "gzip"),
        *b.metadata(),
        ("x-trace", "7"),
    ]
    fwd = forwardable_metadata(md)
    assert fwd == (*b.metadata(), ("x-trace", "7"))
    assert StreamBinding.from_metadata(fwd) == StreamBinding.from_metadata(md) == b


def test_channel_cache_is_bounded() -> None:
    model = UplinkModel(ChannelSettings(mode="levels"), max_hold_s=5.0)
    for i in range(2500):
        model.channel(f"pair-{i}", 0)
        model.channel(f"pair-{i}", 1 + i)  # a pair's next episode: another channel
    assert len(model._channels) == 4096
    assert model.channel("pair-2499", 2500) is model.channel("pair-2499", 2500)


def test_episode_seed_keys_the_gain_sequence() -> None:
    """Slots restart at 0 every episode: two episodes (layout seeds) of one pair get different
    gain and loss sequences, the same seed the same ones (in any process: a fresh model), and
    each is the in-process pair's channel of that episode (ugvedge.channel.episode_channel)."""
    cs = ChannelSettings(mode="levels", seed=3, loss_prob=0.3)

    def episode(model: UplinkModel, seed: int) -> list[tuple[float, bool]]:
        return [
            (
                (a := model.admit(frame(role=r, slot=t, seed=seed), "p-1", r)).gain_db,
                a.drop is None,
            )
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
