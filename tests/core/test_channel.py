"""ShannonChannel: closed-form rates and delays, gain distributions, determinism, frame loss."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ugvedge.channel import ShannonChannel, stable_uniform
from ugvedge.codec import LsaCodec
from ugvedge.config import ChannelSettings
from ugvedge.frames import build_uplink_frame, frame_bits, paper_bits

TOKEN = "t" * 32  # secrets.token_urlsafe(24) is 32 characters


@pytest.fixture(scope="module")
def codec() -> LsaCodec:
    rng = np.random.default_rng(0)
    return LsaCodec.fit(rng.random((300, 128)))


def _front_frame_k127(codec: LsaCodec):
    return build_uplink_frame(
        token=TOKEN,
        pair_id="pair-0000",
        role="front",
        slot=123,
        latent_z=np.full(127, 0.25, dtype=np.float32),
        k=127,
        codec=codec,
        dtype="float32",
        goal=(7.5, 0.3, -0.2),
        scan_time_s=12.3,
        episode_seed=200_003,
    )


def test_closed_form_rates_with_defaults() -> None:
    ch = ShannonChannel(ChannelSettings(), "pair-0000")
    # B log2(1 + p g / N0) with B = 200 kHz, p = 0.1 W, N0 = 1e-3 W: SNR = 100 g
    assert ch.rate_bps(-30.0) == pytest.approx(200e3 * math.log2(1.1), rel=1e-12)  # 27.50 kbit/s
    assert ch.rate_bps(0.0) == pytest.approx(200e3 * math.log2(101.0), rel=1e-12)  # 1.332 Mbit/s
    assert ch.rate_bps(30.0) == pytest.approx(200e3 * math.log2(100_001.0), rel=1e-12)  # 3.32 M


def test_t_up_paper_bits_k127_float32() -> None:
    ch = ShannonChannel(ChannelSettings(), "pair-0000")
    bits = paper_bits(127, "float32")
    assert bits == 4064
    assert ch.t_up_s(bits, -30.0) == pytest.approx(4064 / (200e3 * math.log2(1.1)))
    assert ch.t_up_s(bits, -30.0) == pytest.approx(0.1478, abs=1e-4)  # ~150 ms
    assert ch.t_up_s(bits, 30.0) == pytest.approx(4064 / (200e3 * math.log2(100_001.0)))
    assert ch.t_up_s(bits, 30.0) == pytest.approx(0.001223, abs=1e-6)  # ~1 ms


def test_t_up_real_frame_bits_k127_float32(codec: LsaCodec) -> None:
    frame = _front_frame_k127(codec)
    # Exact composition of the serialized front frame (bytes: tag + length + value):
    # payload 1+2+508, token 1+1+32, pair_id 1+1+9, role 2, slot 2, k 2, dtype 2,
    # codec_id 1+1+3, codec_version 1+1+16, goal 1+1+3*5, scan_time_s 1+8; episode_seed (1+3)
    # is on the wire but not counted (emulator bookkeeping, like the stamp: frames.frame_bits)
    expected_bytes = 511 + 34 + 11 + 2 + 2 + 2 + 2 + 5 + 18 + 17 + 9
    assert frame_bits(frame) == expected_bytes * 8 == 4904
    assert frame.ByteSize() == expected_bytes + 4
    ch = ShannonChannel(ChannelSettings(), "pair-0000")
    t_low = ch.t_up_s(frame_bits(frame), -30.0)
    t_high = ch.t_up_s(frame_bits(frame), 30.0)
    assert t_low == pytest.approx(4904 / (200e3 * math.log2(1.1)), rel=1e-9)  # 178.3 ms
    assert 0.14 < t_low < 0.19
    assert t_high == pytest.approx(4904 / (200e3 * math.log2(100_001.0)), rel=1e-9)  # 1.48 ms
    assert 0.001 < t_high < 0.002


def test_levels_uniform_and_deterministic() -> None:
    s = ChannelSettings()
    a = ShannonChannel(s, "pair-7")
    b = ShannonChannel(s, "pair-7")
    n = 7000
    front = np.array([a.gain_db("front", t) for t in range(n)])
    assert np.array_equal(front, [b.gain_db("front", t) for t in range(n)])
    assert set(np.unique(front)) == set(s.levels_db)
    counts = np.array([(front == lv).sum() for lv in s.levels_db])
    expected = n / len(s.levels_db)
    sigma = math.sqrt(n * (1 / 7) * (6 / 7))
    assert np.all(np.abs(counts - expected) < 5 * sigma), counts
    rear = np.array([a.gain_db("rear", t) for t in range(n)])
    # independent roles: the two agree about 1/7 of the time
    assert abs((front == rear).mean() - 1 / 7) < 0.03
    other_pair = np.array([ShannonChannel(s, "pair-8").gain_db("front", t) for t in range(200)])
    other_seed = ShannonChannel(s.model_copy(update={"seed": 1}), "pair-7")
    assert not np.array_equal(front[:200], other_pair)
    assert not np.array_equal(front[:200], [other_seed.gain_db("front", t) for t in range(200)])


def test_same_gain_in_another_process() -> None:
    code = (
        "from ugvedge.channel import ShannonChannel; from ugvedge.config import ChannelSettings;"
        "c = ShannonChannel(ChannelSettings(seed=5), 'p'); "
        "print(repr([c.gain_db(r, t) for r in ('front', 'rear') for t in range(20)]))"
    )
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    ).stdout
    c = ShannonChannel(ChannelSettings(seed=5), "p")
    assert eval(out) == [c.gain_db(r, t) for r in ("front", "rear") for t in range(20)]


def test_rayleigh_mean_power_follows_path_loss() -> None:
    s = ChannelSettings(mode="rayleigh", alpha=3.0, access_point_xy=(1.0, 2.0), min_distance_m=1.0)
    ch = ShannonChannel(s, "pair-0")
    n = 20000
    pos = (1.0 + 6.0, 2.0 + 8.0)  # d = 10 m
    power = np.array([10 ** (ch.gain_db("front", t, pos) / 10) for t in range(n)])
    assert power.mean() == pytest.approx(10.0**-3, rel=0.05)  # E[u] = 1: mean = d^-alpha
    # exponential power: P(u > 1) = e^-1
    assert (power > 1e-3).mean() == pytest.approx(math.exp(-1), abs=0.02)
    # clipped at min_distance_m: at the access point d = 1 m, mean power 1
    near = np.array([10 ** (ch.gain_db("rear", t, (1.0, 2.0)) / 10) for t in range(n)])
    assert near.mean() == pytest.approx(1.0, rel=0.05)
    # same draw u for the same slot: moving only scales the gain by the path loss
    g_far = ch.gain_db("front", 3, pos)
    g_near = ch.gain_db("front", 3, (1.0, 2.0))
    assert g_near - g_far == pytest.approx(30.0)  # 10 log10(10^3)


def test_rayleigh_needs_position_and_roles_are_checked() -> None:
    ch = ShannonChannel(ChannelSettings(mode="rayleigh"), "p")
    with pytest.raises(ValueError, match="position_xy"):
        ch.gain_db("front", 0)
    with pytest.raises(ValueError, match="role"):
        ch.gain_db("middle", 0, (1.0, 1.0))
    with pytest.raises(ValueError, match="bits"):
        ch.t_up_s(-1, 0.0)


def test_frame_loss_probability_and_determinism() -> None:
    n = 20000
    ch = ShannonChannel(ChannelSettings(loss_prob=0.2), "p")
    lost = np.array([ch.lost("front", t) for t in range(n)])
    assert lost.mean() == pytest.approx(0.2, abs=0.015)
    assert np.array_equal(lost[:500], [ch.lost("front", t) for t in range(500)])
    # loss draws are separate from gain draws
    gains = np.array([ch.gain_db("front", t) for t in range(n)])
    assert abs(np.corrcoef(lost, gains)[0, 1]) < 0.05
    assert not any(ShannonChannel(ChannelSettings(), "p").lost("rear", t) for t in range(1000))
    assert all(
        ShannonChannel(ChannelSettings(loss_prob=1.0), "p").lost("rear", t) for t in range(1000)
    )


@given(
    g1=st.floats(-60, 60),
    g2=st.floats(-60, 60),
    bits=st.integers(1, 10**7),
)
def test_delay_decreases_with_gain(g1: float, g2: float, bits: int) -> None:
    ch = ShannonChannel(ChannelSettings(), "p")
    lo, hi = sorted((g1, g2))
    assert ch.rate_bps(lo) <= ch.rate_bps(hi)
    assert ch.t_up_s(bits, lo) >= ch.t_up_s(bits, hi) > 0
    assert ch.t_up_s(bits, hi) == pytest.approx(bits / ch.rate_bps(hi))


@given(st.lists(st.text(max_size=5), min_size=1, max_size=4))
def test_stable_uniform_open_interval(key: list[str]) -> None:
    u = stable_uniform(*key)
    assert 0.0 < u < 1.0 and u == stable_uniform(*key)
