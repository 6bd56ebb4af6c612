"""ShannonChannel: closed-form rates and delays, the three gain modes (markov, levels, rayleigh),
determinism, frame loss."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ugvedge.channel import (
    MARKOV_BLOCK_SLOTS,
    ShannonChannel,
    episode_channel,
    markov_transition_matrix,
    stable_uniform,
    stable_uniforms,
)
from ugvedge.config import ChannelSettings
from ugvedge.frames import build_uplink_frame, frame_bits, paper_bits


def _front_frame_k127():
    return build_uplink_frame(
        role="front",
        slot=123,
        latent_z=np.full(127, 0.25, dtype=np.float32),
        dtype="float32",
        goal=(7.5, 0.3, -0.2),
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


def test_t_up_real_frame_bits_k127_float32() -> None:
    frame = _front_frame_k127()
    # Exact composition of the serialized front frame (bytes: tag + length + value): slot 1+1,
    # k 1+1, payload 1+2+508, goal (packed floats) 1+1+12; the emulation fields (episode seed:
    # 1+1+1+3) are on the wire but not counted (emulator bookkeeping, like the stamp:
    # frames.frame_bits)
    expected_bytes = 2 + 2 + 511 + 14
    assert frame_bits(frame) == expected_bytes * 8 == 4232
    assert frame.ByteSize() == expected_bytes + 6
    ch = ShannonChannel(ChannelSettings(), "pair-0000")
    t_low = ch.t_up_s(frame_bits(frame), -30.0)
    t_high = ch.t_up_s(frame_bits(frame), 30.0)
    assert t_low == pytest.approx(4232 / (200e3 * math.log2(1.1)), rel=1e-9)  # 153.9 ms
    assert 0.14 < t_low < 0.19
    assert t_high == pytest.approx(4232 / (200e3 * math.log2(100_001.0)), rel=1e-9)  # 1.27 ms
    assert 0.001 < t_high < 0.002


def test_levels_uniform_and_deterministic() -> None:
    s = ChannelSettings(mode="levels")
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


def test_levels_outputs_are_those_of_the_i_i_d_draw() -> None:
    """levels mode: level index floor(u * n) of the "gain" stream's uniform, as it always was."""
    s = ChannelSettings(mode="levels", seed=3)
    ch = ShannonChannel(s, "pair-3")
    for t in range(50):
        u = stable_uniform("gain", 3, "pair-3", "rear", t)
        assert ch.gain_db("rear", t) == s.levels_db[int(u * 7)]


@pytest.mark.parametrize("mode", ["markov", "levels", "rayleigh"])
def test_same_gain_in_another_process(mode: str) -> None:
    """Another process, asking the slots in the opposite order, gets the same gains."""
    code = (
        "from ugvedge.channel import ShannonChannel; from ugvedge.config import ChannelSettings;"
        f"c = ShannonChannel(ChannelSettings(seed=5, mode={mode!r}), 'p'); "
        "g = {(r, t): c.gain_db(r, t, (3.0 + 0.05 * t, 4.0)) for r in ('front', 'rear') "
        "for t in range(0, 1301, 7)[::-1]}; print(repr(sorted(g.items())))"
    )
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    ).stdout
    c = ShannonChannel(ChannelSettings(seed=5, mode=mode), "p")
    here = {
        (r, t): c.gain_db(r, t, (3.0 + 0.05 * t, 4.0))
        for r in ("front", "rear")
        for t in range(0, 1301, 7)
    }
    assert eval(out) == sorted(here.items())


def test_rayleigh_mean_power_follows_path_loss() -> None:
    s = ChannelSettings(
        mode="rayleigh",
        alpha=3.0,
        access_point_xy=(1.0, 2.0),
        min_distance_m=1.0,
        reference_distance_m=1.0,
        shadowing_sigma_db=0.0,  # path loss and fading only
    )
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
    # same draw u for the same slot: without shadowing, moving only scales the gain by the
    # path loss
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
    ch = ShannonChannel(ChannelSettings(loss_prob=0.2, mode="levels"), "p")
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


# -- markov mode ----------------------------------------------------------------------------------
def test_markov_transition_matrix_is_doubly_stochastic_with_uniform_law() -> None:
    for n, p in ((7, 0.9), (7, 0.0), (2, 0.5), (1, 0.3)):
        m = markov_transition_matrix(n, p)
        np.testing.assert_allclose(m.sum(axis=1), 1.0)  # stochastic
        np.testing.assert_allclose(m.sum(axis=0), 1.0)  # doubly stochastic
        uniform = np.full(n, 1 / n)
        np.testing.assert_allclose(uniform @ m, uniform)  # the uniform law is stationary
    m = markov_transition_matrix(7, 0.9)
    assert m[3, 3] == 0.9 and m[3, 2] == m[3, 4] == pytest.approx(0.05)
    assert m[0, 0] == m[6, 6] == pytest.approx(0.95)  # the move out of range keeps the state
    assert np.count_nonzero(m[np.abs(np.subtract.outer(range(7), range(7))) > 1]) == 0
    with pytest.raises(ValueError):
        markov_transition_matrix(7, 1.0)


def test_markov_sampler_follows_the_matrix_and_the_dwell_times() -> None:
    s = ChannelSettings(seed=11)
    ch = ShannonChannel(s, "pair-m")
    n = 300_000  # ~300 blocks: also crosses every block boundary
    x = ch.markov_states("front", 0, n).astype(int)
    steps = np.diff(x)
    assert set(np.unique(steps)) == {-1, 0, 1}  # only +-1 level moves, block boundaries included
    counts = np.zeros((7, 7))
    np.add.at(counts, (x[:-1], x[1:]), 1)
    empirical = counts / counts.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(empirical, markov_transition_matrix(7, 0.9), atol=0.01)
    # dwell: runs of one state; geometric with mean 1 / (1 - p) inside, 2 / (1 - p) at the ends
    change = np.flatnonzero(steps) + 1
    starts = np.concatenate([[0], change])
    lengths = np.diff(np.concatenate([starts, [n]]))[1:-1]  # drop the censored first and last
    levels = x[starts][1:-1]
    inner = lengths[(levels > 0) & (levels < 6)]
    ends = lengths[(levels == 0) | (levels == 6)]
    assert inner.mean() == pytest.approx(1 / (1 - 0.9), rel=0.05)
    assert ends.mean() == pytest.approx(2 / (1 - 0.9), rel=0.08)
    gains = np.array([ch.gain_db("front", t) for t in range(2000)])
    assert np.array_equal(gains, np.asarray(s.levels_db)[x[:2000]])


def test_markov_stationary_law_is_uniform() -> None:
    """Over many episodes and both roles the state is uniform at slot 0 (the chain starts in its
    stationary law) and over the whole episode."""
    s = ChannelSettings()
    first = np.zeros(7)
    occupancy = np.zeros(7)
    paths = 0
    for episode in range(600):
        ch = ShannonChannel(episode_channel(s, 200_000 + episode), "pair-0")
        for role in ("front", "rear"):
            x = ch.markov_states(role, 0, 600)
            first[x[0]] += 1
            occupancy += np.bincount(x, minlength=7)
            paths += 1
    expected = paths / 7
    chi2 = float(((first - expected) ** 2 / expected).sum())
    assert chi2 < 22.46, first  # chi-square, 6 degrees of freedom, p = 0.001
    share = occupancy / occupancy.sum()
    # per-slot states are correlated; ~1200 paths x ~10 independent stretches each
    assert np.abs(share - 1 / 7).max() < 0.012, share


def test_markov_pure_function_of_slot_in_any_order() -> None:
    s = ChannelSettings(seed=2)
    fresh = ShannonChannel(s, "pair-o")
    g500 = fresh.gain_db("rear", 500)
    walked = ShannonChannel(s, "pair-o")
    assert [walked.gain_db("rear", t) for t in range(501)][-1] == g500
    backwards = ShannonChannel(s, "pair-o")
    seq = [backwards.gain_db("front", t) for t in range(3000, -1, -1)][::-1]
    assert seq == [ShannonChannel(s, "pair-o").gain_db("front", t) for t in range(3001)]
    # far slots (a frame may carry any uint32 slot) need only the blocks around them
    far = 2**32 - 1
    a = ShannonChannel(s, "pair-o").gain_db("front", far)
    assert a in s.levels_db
    many = ShannonChannel(s, "pair-o")
    for blk in range(40):  # evicts block 0 from the LRU cache, then recomputes it
        many.gain_db("front", blk * MARKOV_BLOCK_SLOTS)
    assert many.gain_db("rear", 500) == g500 and many.gain_db("front", far) == a
    states = fresh.markov_states("rear", MARKOV_BLOCK_SLOTS - 5, MARKOV_BLOCK_SLOTS + 5)
    assert np.array_equal(
        states, [fresh.markov_states("rear", t, t + 1)[0] for t in range(1019, 1029)]
    )


def test_markov_episodes_roles_and_pairs_differ() -> None:
    s = ChannelSettings()
    paths = {
        (seed, pair, role): ShannonChannel(episode_channel(s, seed), pair)
        .markov_states(role, 0, 600)
        .tobytes()
        for seed in range(20)
        for pair in ("pair-0", "pair-1")
        for role in ("front", "rear")
    }
    assert len(set(paths.values())) == len(paths)


def test_markov_needs_levels_and_a_stay_prob_below_one() -> None:
    with pytest.raises(ValueError, match="levels_db"):
        ShannonChannel(ChannelSettings(levels_db=()), "p")
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError):
            ChannelSettings(stay_prob=bad)
    one = ShannonChannel(ChannelSettings(levels_db=(5.0,)), "p")
    assert {one.gain_db("front", t) for t in range(100)} == {5.0}
    unsorted = ShannonChannel(ChannelSettings(levels_db=(10.0, -10.0, 0.0)), "p")
    g = np.array([unsorted.gain_db("front", t) for t in range(5000)])
    assert set(np.abs(np.diff(g))) <= {0.0, 10.0}  # states are the sorted levels


def test_markov_path_is_cheap() -> None:
    s = ChannelSettings()
    t0 = time.perf_counter()
    for episode in range(50):
        ShannonChannel(episode_channel(s, episode), "pair-0").markov_states("front", 0, 600)
    per_path = (time.perf_counter() - t0) / 50
    assert per_path < 0.005, per_path  # ~0.3 ms measured; loose for a loaded CI machine


def test_stable_uniforms_prefix_of_stable_uniform_stream() -> None:
    u = stable_uniforms(5, "k", 1)
    assert u[0] == stable_uniform("k", 1)
    assert np.array_equal(stable_uniforms(3, "k", 1), u[:3])
    assert np.all((u > 0) & (u < 1))


# -- rayleigh mode --------------------------------------------------------------------------------
def _shadow_pairs(sep_m: float, n_fields: int = 300, n_points: int = 40) -> np.ndarray:
    """(S(r), S(r + dr)) over many fields, |dr| = ``sep_m`` in random directions."""
    rng = np.random.default_rng(4)
    s = ChannelSettings(mode="rayleigh")
    out = []
    for seed in range(n_fields):
        ch = ShannonChannel(episode_channel(s, seed), "pair-0")
        base = rng.uniform(0, 25, (n_points, 2))
        ang = rng.uniform(0, 2 * np.pi, n_points)
        other = base + sep_m * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        out.append(np.stack([ch.shadowing_db(base), ch.shadowing_db(other)], axis=1))
    return np.concatenate(out)


def test_shadowing_is_gaussian_with_exponential_correlation() -> None:
    s = ChannelSettings()
    sigma, d_c = s.shadowing_sigma_db, s.shadowing_decorrelation_m
    z = _shadow_pairs(0.0)[:, 0]
    assert z.std() == pytest.approx(sigma, rel=0.06)
    assert abs(z.mean()) < 0.1 * sigma
    kurtosis = float(np.mean((z - z.mean()) ** 4) / z.var() ** 2)
    assert kurtosis == pytest.approx(3.0, abs=0.3)  # Gaussian marginal
    for sep in (1.0, 2.5, 5.0, 10.0):
        pairs = _shadow_pairs(sep)
        rho = float(np.corrcoef(pairs[:, 0], pairs[:, 1])[0, 1])
        assert rho == pytest.approx(math.exp(-sep / d_c), abs=0.06), (sep, rho)


def test_shadowing_is_a_property_of_place() -> None:
    s = ChannelSettings(mode="rayleigh", seed=9)
    a, b = ShannonChannel(s, "pair-s"), ShannonChannel(s, "pair-s")
    pos = (4.25, 11.5)
    assert a.local_mean_gain_db(pos) == b.local_mean_gain_db(pos)
    # both UGVs see the same local mean at the same place: their gains differ by fading only
    for t in range(20):
        fade = {
            r: 10 * math.log10(-math.log(stable_uniform("gain", 9, "pair-s", r, t)))
            for r in ("front", "rear")
        }
        for r in ("front", "rear"):
            assert a.gain_db(r, t, pos) == pytest.approx(a.local_mean_gain_db(pos) + fade[r])
    assert ShannonChannel(s, "pair-t").local_mean_gain_db(pos) != a.local_mean_gain_db(pos)
    d = math.dist(pos, s.access_point_xy)
    assert a.local_mean_gain_db(pos) == pytest.approx(
        -30 * math.log10(d / s.reference_distance_m) + float(a.shadowing_db(np.array([pos]))[0])
    )


def test_fading_is_iid_slot_to_slot_at_a_fixed_place() -> None:
    ch = ShannonChannel(ChannelSettings(mode="rayleigh", seed=1), "pair-f")
    pos = (6.0, 3.0)
    mean = ch.local_mean_gain_db(pos)
    power = np.array([10 ** ((ch.gain_db("front", t, pos) - mean) / 10) for t in range(20000)])
    assert power.mean() == pytest.approx(1.0, rel=0.03)  # unit-mean exponential power
    assert (power > 1.0).mean() == pytest.approx(math.exp(-1), abs=0.015)
    for lag in (1, 2, 10):
        assert abs(np.corrcoef(power[:-lag], power[lag:])[0, 1]) < 0.03


def test_rayleigh_median_gain_over_the_warehouse_is_mid_levels() -> None:
    """The default calibration (docs/CHANNEL.md): the median gain along the routes of 100
    layouts lies near 0 dB, the middle of the levels' range, and almost all of it inside."""
    from training.channel_plot import calibration_seeds, route_gains
    from ugvedge.config import Settings

    settings = Settings()
    r = route_gains(settings.channel, settings.sim, calibration_seeds(settings, 50))
    g = r["gain_db"]
    assert -30.0 < np.median(g) < 30.0
    assert abs(np.median(g)) < 3.0
    assert np.mean((g >= -30.0) & (g <= 30.0)) > 0.95
